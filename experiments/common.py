"""What every experiment records beside its numbers: device, versions, commit, command."""

from __future__ import annotations

import argparse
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


def write_with_markdown(name: str, runs: list, markdown, out_dir: pathlib.Path) -> dict:
    """Write `{"runs", "command", "provenance"}` as `<name>.json` and `markdown` of it as
    `<name>.md` under `out_dir`, print the Markdown and return the record (the command is
    the calling script's, as it was started)."""
    import sys

    record = {"runs": runs,
              "command": "python experiments/" + pathlib.Path(sys.argv[0]).name + " "
                         + " ".join(sys.argv[1:]),
              "provenance": provenance()}
    write(name, record, out_dir)
    text = markdown(record)
    (pathlib.Path(out_dir) / f"{name}.md").write_text(text)
    print(text)
    return record


def save_figure(fig, path: pathlib.Path) -> None:
    """Lay out, write as PNG and close a matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def patch_brax_for_new_jax() -> None:
    """brax 0.14.2's PPO calls `jax.device_put_replicated`, removed in jax 0.8: a stand-in
    that stacks one copy per device on the first (every caller here uses one device)."""
    import jax

    if hasattr(jax, "device_put_replicated"):
        return
    import jax.numpy as jnp

    def device_put_replicated(tree, devices):
        return jax.device_put(jax.tree.map(lambda x: jnp.stack([x] * len(devices)), tree),
                              devices[0])

    jax.device_put_replicated = device_put_replicated


def runs_parser(doc: str, run_help: str) -> argparse.ArgumentParser:
    """The command line of a script that reads run folders: `--run` (repeatable),
    `--tag` (names its output) and `--out`; a script adds its own options."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help=run_help)
    parser.add_argument("--tag", required=True)
    parser.add_argument("--out", default=str(RESULTS))
    return parser


def run_folders(paths: list[str], needs: str, missing: str) -> list[pathlib.Path]:
    """`paths` as run folders, each checked to hold `needs` (a relative path) before
    anything is read; otherwise exit naming the folder and what it lacks."""
    runs = [pathlib.Path(path) for path in paths]
    for run_dir in runs:
        if not (run_dir / needs).exists():
            raise SystemExit(f"--run {run_dir}: {missing}")
    return runs


def written_by(record: dict) -> str:
    """The closing line of a `write_with_markdown` record's Markdown."""
    where = record["provenance"]
    return (f"Written by `{record['command']}`, commit {where['commit']}, "
            f"{where['device']}, {where['date']}.")
