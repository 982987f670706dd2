"""experiments/cache_keys.py: compilations from jax's log, paired by what they compute."""

import pathlib
import subprocess
import sys

import pytest

EXPERIMENTS = pathlib.Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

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


def _parts(computation: str, options: str = "0a") -> dict[str, str]:
    return {"computation": computation, "compile_options": options, "XLA flags": "e3"}


def test_compilations_pair_by_computation_and_name_the_parts_that_differ():
    # A name compiled for two stages (c1, c2) in the first process, for the second
    # stage alone, under other options (another cache folder), and for a new shape
    # (c3) in the second.
    first = cache_keys.compilations(_log(("jit_train_chunk", "aa", _parts("c1")),
                                         ("jit_train_chunk", "bb", _parts("c2")),
                                         ("jit_init", "cc", _parts("d1"))))
    second = cache_keys.compilations(_log(("jit_train_chunk", "dd", _parts("c2", "0b")),
                                          ("jit_train_chunk", "ee", _parts("c3")),
                                          ("jit_init", "cc", _parts("d1")), hit=True))
    assert first[1] == cache_keys.Compilation("jit_train_chunk", "jit_train_chunk-bb",
                                              _parts("c2"))
    assert cache_keys.compare(first, second) == {
        "jit_init": {"same": 1, "differ": [], "only_first": 0, "only_second": 0},
        "jit_train_chunk": {"same": 0, "differ": [["compile_options"]], "only_first": 1,
                            "only_second": 1}}


def test_a_computation_compiled_under_two_keys_in_one_log_is_not_counted_same():
    """A process that read a program back once and compiled it again under other
    options: that computation differs, though the other log's key matches one of its."""
    first = cache_keys.compilations(_log(("jit_train_chunk", "aa", _parts("c1")),
                                         ("jit_train_chunk", "bb", _parts("c1", "0b"))))
    second = cache_keys.compilations(_log(("jit_train_chunk", "aa", _parts("c1")), hit=True))
    assert cache_keys.compare(first, second)["jit_train_chunk"] == {
        "same": 0, "differ": [["compile_options"]], "only_first": 0, "only_second": 0}


def test_the_command_prints_one_program_and_refuses_one_neither_log_compiled(tmp_path):
    for name, options in (("a.log", "0a"), ("b.log", "0b")):
        (tmp_path / name).write_text(_log(("jit_train_chunk", options, _parts("c1", options))))

    def run(*extra):
        return subprocess.run([sys.executable, str(EXPERIMENTS / "cache_keys.py"),
                               str(tmp_path / "a.log"), str(tmp_path / "b.log"), *extra],
                              capture_output=True, text=True)

    assert run("--program", "jit_train_chunk").stdout == (
        "jit_train_chunk: 0 same; other keys: compile_options; only in the first log: 0, "
        "only in the second: 0\n")
    refused = run("--program", "jit_flush")
    assert refused.returncode != 0 and "--program jit_flush: compiled in neither log" in refused.stderr


def test_a_log_without_the_key_parts_is_refused():
    with pytest.raises(SystemExit, match="JAX_DEBUG_LOG_MODULES"):
        cache_keys.compilations("DEBUG:jax._src.compiler:Persistent compilation cache hit for "
                                "'jit_x' with key 'jit_x-aa'")
