"""What every experiment records beside its numbers: device, versions, commit, command."""

from __future__ import annotations

import pathlib

from tcrl_jax.provenance import provenance  # noqa: F401  (experiments import it from here)

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def write(name: str, payload: dict, out_dir: pathlib.Path | None = None) -> pathlib.Path:
    """Write results atomically as JSON (the library's own writer)."""
    from tcrl_jax.logging import write_json

    out_dir = pathlib.Path(out_dir or RESULTS)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    write_json(path, payload)
    return path
