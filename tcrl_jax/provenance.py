"""What a result records beside its numbers: command, device, versions, commit, date."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys


def provenance() -> dict:
    import jax

    # TCRL_COMMIT wins: the GPU machine's copy of the tree may carry a stale .git.
    commit, dirty = os.environ.get("TCRL_COMMIT") or None, False
    if commit is None:
        try:
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True, check=True).stdout.strip()
            dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                        capture_output=True, text=True).stdout.strip())
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
    versions = {}
    for module in ("jax", "jaxlib", "mujoco", "brax", "flax", "optax"):
        try:
            versions[module] = __import__(module).__version__
        except ImportError:
            versions[module] = None
    device = jax.devices()[0]
    return {
        "command": " ".join(["python", *sys.argv]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit + ("+dirty" if dirty else ""),
        "device": f"{device.platform}: {getattr(device, 'device_kind', str(device))}",
        "num_devices": jax.device_count(),
        # What float32 matrix products computed in (TF32 on recent NVIDIA GPUs by default).
        "matmul_precision": jax.config.jax_default_matmul_precision or "default",
        "host": platform.node(),
        "python": platform.python_version(),
        "versions": versions,
    }
