"""experiments/cache_keys.py: a program's key parts from jax's log, and which differ."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import cache_keys  # noqa: E402


def _log(*programs: tuple[str, str, dict[str, str]], hit: bool = False) -> str:
    """jax's debug lines for each (name, key, parts), as jax._src.cache_key and
    jax._src.compiler write them, between other lines."""
    lines = ["WARNING: something else"]
    for name, key, parts in programs:
        for part, digest in parts.items():
            lines.append(f"DEBUG:jax._src.cache_key:get_cache_key hash of serialized {part}: "
                         f"{digest}")
            lines.append(f"DEBUG:jax._src.cache_key:get_cache_key hash after serializing "
                         f"{part}: ffff")
        verdict = "Persistent compilation cache hit" if hit else "PERSISTENT COMPILATION CACHE MISS"
        lines.append(f"DEBUG:jax._src.compiler:{verdict} for '{name}' with key '{name}-{key}'")
    return "\n".join(lines)


def test_the_parts_that_differ_are_named_and_equal_keys_are_left_out():
    same = {"computation": "c1", "compile_options": "0a", "XLA flags": "e3"}
    moved = dict(same, compile_options="0b")  # another cache folder: the options differ
    first = cache_keys.program_keys(_log(("jit_train_chunk", "aa", same), ("jit_init", "bb", same)))
    second = cache_keys.program_keys(_log(("jit_train_chunk", "cc", moved), ("jit_init", "bb", same),
                                          ("jit_flush", "dd", same), hit=True))
    assert first["jit_train_chunk"] == {"key": "jit_train_chunk-aa", "parts": same}
    assert cache_keys.differences(first, second) == {"jit_train_chunk": ["compile_options"]}


def test_a_program_compiled_twice_keeps_its_last_key():
    first = cache_keys.program_keys(_log(("jit_train_chunk", "aa", {"computation": "c1"}),
                                         ("jit_train_chunk", "bb", {"computation": "c2"})))
    assert first == {"jit_train_chunk": {"key": "jit_train_chunk-bb",
                                         "parts": {"computation": "c2"}}}


def test_a_log_without_the_key_parts_is_refused():
    with pytest.raises(SystemExit, match="JAX_DEBUG_LOG_MODULES"):
        cache_keys.program_keys("DEBUG:jax._src.compiler:Persistent compilation cache hit for "
                                "'jit_x' with key 'jit_x-aa'")
