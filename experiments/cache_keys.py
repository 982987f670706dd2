"""Why a process missed jax's compile cache: the programs two processes compiled, paired
by what they compute, and the parts of their cache keys that differ.

    JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler python -m tcrl_jax.train ... > A.log 2>&1
    ... the same for the second process > B.log ...
    python experiments/cache_keys.py A.log B.log [--program jit_train_chunk_alongside]

jax logs, for every program it compiles with a cache, the hash of each part of its key
(`get_cache_key hash of serialized <part>`) and then the key with the program's name
(`cache hit` / `CACHE MISS for '<name>' with key '<key>'`). The `computation` part is the
program itself, without its source locations; a name is compiled many times over (each
stage, each shape), so compilations pair by name and computation. For each program name
this prints how many of its computations both logs compiled under equal keys, the key
parts that differ for those under different keys (`compile_options` holds, among others,
the cache folder's path), and how many computations one log alone compiled (another
shape, sharding or program: what a miss compiled that the other process did not).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import pathlib
import re

PART = re.compile(r"get_cache_key hash of serialized (.+?): ([0-9a-f]+)\s*$")
KEY = re.compile(r"(?:cache hit|CACHE MISS) for '([^']+)' with key '([^']+)'", re.IGNORECASE)
LOGGING = "JAX_DEBUG_LOG_MODULES=jax._src.cache_key,jax._src.compiler"


@dataclasses.dataclass(frozen=True)
class Compilation:
    """One program jax compiled (or read back): its name, cache key and the key's parts."""
    name: str
    key: str
    parts: dict[str, str]


def compilations(text: str) -> list[Compilation]:
    """The compilations of a log, in order; each key's parts are the lines before it."""
    found: list[Compilation] = []
    parts: dict[str, str] = {}
    for line in text.splitlines():
        if part := PART.search(line):
            parts[part.group(1)] = part.group(2)
        elif key := KEY.search(line):
            if "computation" not in parts:
                raise SystemExit(f"the cache key of {key.group(1)} without its parts: log with "
                                 f"{LOGGING}")
            found.append(Compilation(key.group(1), key.group(2), parts))
            parts = {}
    return found


def compare(first: list[Compilation], second: list[Compilation]) -> dict[str, dict]:
    """Per program name: `same` (computations both logs compiled under one key alone),
    `differ` (per computation compiled under more than one key, across or within the
    logs: the key parts that differ between any two of its keys), `only_first` and
    `only_second` (computations one log alone compiled)."""
    def by_computation(found):
        table = collections.defaultdict(lambda: collections.defaultdict(dict))
        for compilation in found:
            table[compilation.name][compilation.parts["computation"]][compilation.key] = compilation
        return table

    ones, twos = by_computation(first), by_computation(second)
    result = {}
    for name in sorted(ones.keys() | twos.keys()):
        one, two = ones.get(name, {}), twos.get(name, {})
        both = one.keys() & two.keys()
        differ = []
        for computation in sorted(both):
            keyed = {**one[computation], **two[computation]}
            if len(keyed) > 1:
                differ.append(sorted({part for a in keyed.values() for b in keyed.values()
                                      for part in a.parts.keys() | b.parts.keys()
                                      if a.parts.get(part) != b.parts.get(part)}))
        result[name] = {"same": len(both) - len(differ), "differ": differ,
                        "only_first": len(one.keys() - both), "only_second": len(two.keys() - both)}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs=2, type=pathlib.Path)
    parser.add_argument("--program", help="only this program name (e.g. jit_train_chunk)")
    args = parser.parse_args()
    first, second = (compilations(path.read_text(errors="replace")) for path in args.logs)
    for path, found in zip(args.logs, (first, second)):
        if not found:
            raise SystemExit(f"{path}: no cache keys logged; run it with {LOGGING}")
    compared = compare(first, second)
    if args.program:
        if args.program not in compared:
            raise SystemExit(f"--program {args.program}: compiled in neither log; compiled: "
                             f"{sorted(compared)}")
        compared = {args.program: compared[args.program]}
    for name, counts in compared.items():
        differ = "; ".join(", ".join(parts) or "(the logged parts are equal)"
                           for parts in counts["differ"]) or "none"
        print(f"{name}: {counts['same']} same; other keys: {differ}; only in the first log: "
              f"{counts['only_first']}, only in the second: {counts['only_second']}")


if __name__ == "__main__":
    main()
