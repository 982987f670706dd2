"""Why a process missed jax's compile cache: the parts of each program's cache key, from
the logs of two processes, and the parts that differ between them.

    JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler python -m tcrl_jax.train ... > A.log 2>&1
    ... the same for the second process > B.log ...
    python experiments/cache_keys.py A.log B.log [--program jit_train_chunk_alongside]

jax logs, for every program it compiles with a cache, the hash of each part of its key
(`get_cache_key hash of serialized <part>`) and then the key with the program's name
(`cache hit` / `CACHE MISS for '<name>' with key '<key>'`). For each program name both
logs compiled, this prints the keys of its last compilation in each and, where they
differ, which parts do ("computation" is the program itself, without its source
locations; "compile_options" includes the cache folder's path). Found on the 2-core CPU,
2026-12-25: two processes with the same program but different cache folders differ in
compile_options alone.
"""

from __future__ import annotations

import argparse
import pathlib
import re

PART = re.compile(r"get_cache_key hash of serialized (.+?): ([0-9a-f]+)\s*$")
KEY = re.compile(r"(?:cache hit|CACHE MISS) for '([^']+)' with key '([^']+)'", re.IGNORECASE)


def program_keys(text: str) -> dict[str, dict]:
    """Per program name, its last compilation's key and key parts ({part: hash})."""
    programs: dict[str, dict] = {}
    parts: dict[str, str] = {}
    for line in text.splitlines():
        if found := PART.search(line):
            parts[found.group(1)] = found.group(2)
        elif found := KEY.search(line):
            if not parts:
                raise SystemExit(f"a cache key without its parts ({found.group(1)}): log "
                                 "with JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler")
            programs[found.group(1)] = {"key": found.group(2), "parts": parts}
            parts = {}
    return programs


def differences(first: dict[str, dict], second: dict[str, dict]) -> dict[str, list[str]]:
    """Per program both compiled with different keys, the key parts that differ."""
    return {name: sorted(part for part in first[name]["parts"].keys()
                         | second[name]["parts"].keys()
                         if first[name]["parts"].get(part) != second[name]["parts"].get(part))
            for name in sorted(first.keys() & second.keys())
            if first[name]["key"] != second[name]["key"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs=2, type=pathlib.Path)
    parser.add_argument("--program", help="only this program name (e.g. jit_train_chunk)")
    args = parser.parse_args()
    first, second = (program_keys(path.read_text(errors="replace")) for path in args.logs)
    for path, found in zip(args.logs, (first, second)):
        if not found:
            raise SystemExit(f"{path}: no cache keys logged; run it with "
                             "JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler")
    names = sorted(first.keys() & second.keys())
    if args.program:
        if args.program not in names:
            raise SystemExit(f"--program {args.program}: not compiled in both logs; "
                             f"both compiled: {names}")
        names = [args.program]
    differ = differences(first, second)
    for name in names:
        print(f"{name}: " + (f"differs in {', '.join(differ[name])}" if name in differ
                             else "same key"))


if __name__ == "__main__":
    main()
