"""experiments/device_call.sh: what a device call leaves in $OUT comes back whole."""

import os
import pathlib
import subprocess
import sys
import tarfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

WRITER = """import pathlib, sys
out, name = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[0]).stem
for index in range(int(sys.argv[2])):
    (out / f"{name}_{index}.json").write_text(str(index))
for index in range(int(sys.argv[3])):
    (out / f"run_{index}.tgz").write_bytes(bytes([index]))
if len(sys.argv) > 4:  # a run's archive in parts (pipeline_run.pack)
    (out / "big.tgz.part00").write_bytes(b"0")
    (out / "big.tgz.part01").write_bytes(b"1")
(out / name / "deep").mkdir(parents=True, exist_ok=True)
(out / name / "deep" / "note.txt").write_text("deep")
print("# wrote them")
"""


def call(out: pathlib.Path, name: str, readings: int, archives: int, parts: bool = False) -> str:
    """device_call.sh --python running a script `name` that writes `readings` files, `archives`
    runs' archives (and with `parts`, one archive in two parts) and one file two folders
    down into `out`; its stdout."""
    out.mkdir(parents=True, exist_ok=True)
    script = out.parent / f"{name}.py"
    script.write_text(WRITER)
    env = {**os.environ, "OUT": str(out), "TCRL_COMMIT": "test", "PYTHON": sys.executable,
           "WHEELS": str(out.parent / "no_wheels"), "PATH": "/usr/bin:/bin"}  # no nvidia-smi
    result = subprocess.run(["bash", "experiments/device_call.sh", "--python", str(script),
                             str(out), str(readings), str(archives), *["parts"] * parts],
                            cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout


def files_under(folder: pathlib.Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_more_files_than_the_tool_returns_travel_in_one_tar_beside_the_runs_archives(
        tmp_path):
    out = tmp_path / "out"
    stdout = call(out, "first", readings=6, archives=2)
    # 6 readings, 2 archives, the deep note and the script's log: 10 files.
    assert "held 10 files, more than the 8 the device tool returns: 8 of them are in " \
        "bundle_first.tar" in stdout
    assert files_under(out) == ["bundle_first.tar", "run_0.tgz", "run_1.tgz"]
    with tarfile.open(out / "bundle_first.tar") as bundle:
        names = sorted(name.removeprefix("./") for name in bundle.getnames()
                       if bundle.getmember(name).isfile())
        assert names == sorted([*[f"first_{i}.json" for i in range(6)], "first.txt",
                                "first/deep/note.txt"])
        assert bundle.extractfile("./first_5.json").read() == b"5"
        assert b"# wrote them" in bundle.extractfile("./first.txt").read()
    # Later calls into the same $OUT, of another script or the same one, leave the first
    # one's bundle as it was; an archive's parts stay beside it.
    first_bundle = (out / "bundle_first.tar").read_bytes()
    call(out, "second", readings=6, archives=0, parts=True)
    call(out, "first", readings=6, archives=0)
    assert files_under(out) == ["big.tgz.part00", "big.tgz.part01", "bundle_first.tar",
                                "bundle_first_2.tar", "bundle_second.tar", "run_0.tgz",
                                "run_1.tgz"]
    assert (out / "bundle_first.tar").read_bytes() == first_bundle
    with tarfile.open(out / "bundle_first_2.tar") as bundle:
        assert "./first_5.json" in bundle.getnames()
        # The second call's log is its own: the first one's is in the first bundle.
        assert b"# wrote them" in bundle.extractfile("./first_2.txt").read()


def test_a_call_within_the_limit_is_left_as_it_is_and_too_many_archives_are_named(
        tmp_path):
    stdout = call(tmp_path / "small", "small", readings=2, archives=1)
    assert "bundle" not in stdout
    assert files_under(tmp_path / "small") == ["run_0.tgz", "small.txt", "small/deep/note.txt",
                                               "small_0.json", "small_1.json"]
    # The same script again: its log goes beside the first one's.
    call(tmp_path / "small", "small", readings=0, archives=0)
    assert files_under(tmp_path / "small") == ["run_0.tgz", "small.txt", "small/deep/note.txt",
                                               "small_0.json", "small_1.json", "small_2.txt"]
    assert (tmp_path / "small" / "small.txt").read_text() == \
        (tmp_path / "small" / "small_2.txt").read_text()
    stdout = call(tmp_path / "many", "many", readings=0, archives=8)
    assert "8 of them runs' archives: more than the 8 the device tool returns" in stdout
