"""What a result records beside its numbers: command, device, versions, commit, date."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import pathlib
import platform
import subprocess
import sys
import tomllib

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent


def source_commit(package_dir: pathlib.Path = PACKAGE_DIR) -> str:
    """The commit of the checkout this library runs from ("+dirty" with tracked changes),
    or "unknown" where it runs from no checkout of its own (an installed copy). Asked of
    the package's folder, not the working directory, which may be another project's
    repository; and only where that repository tracks this file, since an installed copy
    can sit inside one (a virtual environment in a user's project)."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(package_dir), *args], capture_output=True,
                              text=True)

    try:
        if git("ls-files", "--error-unmatch", pathlib.Path(__file__).name).returncode:
            return "unknown"
        commit = git("rev-parse", "--short", "HEAD").stdout.strip()
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except OSError:  # no git on this machine
        return "unknown"
    return (commit + ("+dirty" if dirty else "")) if commit else "unknown"


def library_version(package_dir: pathlib.Path = PACKAGE_DIR) -> str | None:
    """This library's version: that of the `pyproject.toml` beside the package where the
    code runs from a source tree (an editable install, or a tree on PYTHONPATH as on the
    GPU machine, which no installed metadata describes), else the installed
    distribution's, else None."""
    try:
        with open(package_dir.parent / "pyproject.toml", "rb") as file:
            project = tomllib.load(file).get("project", {})
        if project.get("name") == "tcrl-jax" and "version" in project:
            return project["version"]
    except (OSError, tomllib.TOMLDecodeError):
        pass  # an installed copy: no pyproject beside it
    try:
        return importlib.metadata.version("tcrl-jax")
    except importlib.metadata.PackageNotFoundError:
        return None


def provenance() -> dict:
    import jax

    # TCRL_COMMIT wins: the GPU machine's copy of the tree may carry a stale .git.
    commit = os.environ.get("TCRL_COMMIT") or source_commit()
    versions = {"tcrl_jax": library_version()}
    for module in ("jax", "jaxlib", "mujoco", "brax", "flax", "optax"):
        try:
            versions[module] = __import__(module).__version__
        except ImportError:
            versions[module] = None
    device = jax.devices()[0]
    return {
        "command": " ".join(["python", *sys.argv]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit,
        "device": f"{device.platform}: {getattr(device, 'device_kind', str(device))}",
        "num_devices": jax.device_count(),
        # What float32 matrix products computed in (TF32 on recent NVIDIA GPUs by default).
        "matmul_precision": jax.config.jax_default_matmul_precision or "default",
        # XLA's settings, e.g. --xla_gpu_deterministic_ops=true: without it one GPU program
        # need not repeat its results to the bit (RESULTS.md, "one evaluation repeated").
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "host": platform.node(),
        "python": platform.python_version(),
        "versions": versions,
    }
