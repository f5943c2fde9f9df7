"""Bad input, across the commands: one line on stderr naming the flag or file, exit 2, no
traceback, and nothing written.  Speeds, output paths, kernels a car cannot start under,
files that are not policies; and a disk that fills up while a result is written."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from shared.errors import InputError
from viable.cli import main

ROOT = Path(__file__).resolve().parents[1]
LAPTOP = str(ROOT / "deploy" / "loopback" / "laptop.json5")
SIM_CAR = str(ROOT / "deploy" / "loopback" / "sim-car.json5")


def viable(capsys, *args: str) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `viable ARGS`, in this process."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:            # argparse's refusals
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def refused(capsys, *args: str, says: str, code: int = 2) -> str:
    rc, out, err = viable(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == code and len(lines) == 1 and says in lines[0] and "Traceback" not in err, (args, rc, err)
    return lines[0]


@pytest.fixture
def a_file(tmp_path) -> Path:
    """A regular file: any path under it cannot be made (for root too)."""
    path = tmp_path / "a-file"
    path.write_text("not a folder\n")
    return path


# ---------------------------------------------------------------------- speeds
@pytest.mark.parametrize("args", [
    ("sim", "--steps", "5"),
    ("eval", "--policy", "pure-pursuit"),
    ("kernel", "build", "-o", "never.kernel"),
    ("actor", "--platform", "sim", "--config", SIM_CAR),
])
@pytest.mark.parametrize("speed", ["100", "0", "-2", "nan", "fast"])
def test_every_command_refuses_the_same_speeds(capsys, tmp_path, monkeypatch, args, speed):
    monkeypatch.chdir(tmp_path)
    line = refused(capsys, *args, "--speed", speed, says="argument --speed: must be a finite number in (0, 10] m/s")
    assert speed in line and list(tmp_path.iterdir()) == []


def test_number_flags_are_checked_where_they_are_parsed(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    refused(capsys, "actor", "--platform", "sim", "--config", SIM_CAR, "--drain", "-1", says="argument --drain")
    refused(capsys, "actor", "--platform", "sim", "--config", SIM_CAR, "--wait-ready", "0", says="--wait-ready")
    refused(capsys, "fake-car", "--rate", "0", says="argument --rate: must be a finite number > 0")
    refused(capsys, "fake-car", "--seconds", "-1", says="argument --seconds")
    refused(capsys, "view", "--connect", "tcp/127.0.0.1:7447", "--serve", "--port", "70000", says="--port")
    refused(capsys, "view", "--connect", "tcp/127.0.0.1:7447", "--serve", "--seconds", "0", says="--seconds")
    refused(capsys, "ros2-check", "--connect", "tcp/127.0.0.1:7447", "--speed", "6",
            says="argument --speed: must be a finite number in [0, 5] m/s")
    refused(capsys, "kernel", "build", "-o", "never.kernel", "--margin", "-0.1", says="argument --margin")
    refused(capsys, "kernel", "build", "-o", "never.kernel", "--max-steer", "0", says="max_steer must be > 0")
    refused(capsys, "sim", "--friction-scale", "0", says="argument --friction-scale")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------- kernels a car cannot start under
@pytest.fixture(scope="module")
def fast_kernel_file(tmp_path_factory) -> Path:
    """The built-in track's kernel at 8 m/s: nothing of it is viable."""
    from kernels import KernelParams, build_kernel, save_kernel
    from shared.builtin_track import builtin_track

    kernel = build_kernel(builtin_track(), KernelParams(speed=8.0))
    assert kernel.safe_states == 0
    path = tmp_path_factory.mktemp("kernel") / "fast.kernel"
    save_kernel(kernel, path)
    return path


def test_kernel_build_writes_no_kernel_a_car_cannot_start_under(capsys, tmp_path):
    out = tmp_path / "fast.kernel"
    line = refused(capsys, "kernel", "build", "-o", out, "--speed", "8", says=str(out))
    assert "8 m/s has no safe start state on builtin (0 % of track states are viable)" in line
    assert "lower --speed or --margin" in line and not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_a_supervisor_refuses_a_kernel_with_no_safe_start(capsys, fast_kernel_file):
    from kernels import load_kernel
    from shared.builtin_track import builtin_track
    from vehicle.supervisor import Supervisor

    track = builtin_track()
    with pytest.raises(InputError, match="no safe start state"):
        Supervisor(load_kernel(fast_kernel_file, track), track, kernel_file=str(fast_kernel_file))
    line = refused(capsys, "sim", "--steps", "5", "--speed", "8", "--supervisor", fast_kernel_file,
                   says=f"{fast_kernel_file}: the kernel built for 8 m/s has no safe start state")
    assert "rebuild it with a lower --speed" in line


def test_the_default_kernel_for_an_impossible_speed_is_refused_and_not_cached(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("VIABLE_CACHE", str(tmp_path))
    refused(capsys, "eval", "--policy", "pure-pursuit", "--laps", "1", "--speed", "8", "--supervisor",
            says="--speed: the kernel built for 8 m/s has no safe start state on builtin")
    assert not list(tmp_path.rglob("*.kernel"))


# ------------------------------------------------------------ output paths
def _outputs(tmp: Path, bad: Path, kernel: Path) -> list[tuple[tuple, str]]:
    """(command, the flag its error names) for every command's output path set to `bad`."""
    return [
        (("learner", "--config", LAPTOP, "--run-dir", bad), "--run-dir"),
        (("eval", "--policy", "pure-pursuit", "--laps", "1", "--plot", bad / "p.png"), "--plot"),
        (("kernel", "build", "-o", bad / "k.kernel"), "-o"),
        (("kernel", "show", kernel, "--png", bad / "k.png"), "--png"),
        (("kernel", "show", kernel, "--rrd", bad / "k.rrd"), "--rrd"),
        (("view", "--connect", "tcp/127.0.0.1:7447", "--rrd", bad / "v.rrd", "--seconds", "1"), "--rrd"),
        (("track", "export", bad), str(bad)),
        (("actor", "--platform", "sim", "--config", SIM_CAR, "--spool", bad, "--steps", "1"), "--spool"),
    ]


def test_an_output_path_under_a_file_is_refused_before_any_work(capsys, tmp_path, a_file, fast_kernel_file):
    before = a_file.read_text()
    for args, flag in _outputs(tmp_path, a_file / "sub", fast_kernel_file):
        line = refused(capsys, *args, says=flag)
        assert f"{a_file} is a file, not a folder" in line, line
    assert a_file.read_text() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_a_folder_given_as_an_output_file_is_refused(capsys, tmp_path):
    refused(capsys, "kernel", "build", "-o", tmp_path, says=f"-o {tmp_path}: is a folder; give a file name")
    refused(capsys, "eval", "--policy", "pure-pursuit", "--plot", tmp_path, says="--plot")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_an_output_path_in_a_read_only_folder_is_refused(capsys, tmp_path, fast_kernel_file):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        for args, flag in _outputs(tmp_path, locked / "sub", fast_kernel_file):
            line = refused(capsys, *args, says=flag)
            assert f"no permission to write in {locked}" in line, line
        assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o755)


def test_a_folder_that_refuses_files_is_named(capsys, tmp_path, monkeypatch):
    """What a read-only folder does, for root too: the probe file cannot be made."""
    import viable.commands.common as common

    def refuse(*args, **kw):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(common.tempfile, "mkstemp", refuse)
    line = refused(capsys, "eval", "--policy", "pure-pursuit", "--plot", tmp_path / "p.png", says="--plot")
    assert line.endswith(f"no permission to write in {tmp_path}")


def test_the_output_helpers_make_missing_folders_and_leave_nothing_else(tmp_path):
    from viable.commands.common import writable_dir, writable_file

    assert writable_dir(tmp_path / "a" / "b", "--out") == tmp_path / "a" / "b"
    assert writable_file(tmp_path / "c" / "x.png", "--plot") == tmp_path / "c" / "x.png"
    assert (tmp_path / "a" / "b").is_dir() and list((tmp_path / "c").iterdir()) == []
    (tmp_path / "c" / "x.png").write_text("")
    with pytest.raises(InputError, match=r"^--out .*x\.png: is a file, not a folder$"):
        writable_dir(tmp_path / "c" / "x.png", "--out")
    with pytest.raises(InputError, match=r"^--plot .*y\.png: .*x\.png is a file, not a folder$"):
        writable_file(tmp_path / "c" / "x.png" / "y.png", "--plot")


def test_a_full_disk_while_a_result_is_written_is_one_line_naming_the_file(capsys, tmp_path, monkeypatch):
    import shared.atomic

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(shared.atomic.os, "fsync", full)
    line = refused(capsys, "track", "export", tmp_path / "map", code=1, says="No space left on device")
    assert str(tmp_path / "map" / "builtin.png") in line
    assert list((tmp_path / "map").iterdir()) == [], "no temporary file left"


def test_a_full_disk_under_the_kernel_cache_costs_only_the_next_build(capsys, tmp_path, monkeypatch):
    """The kernel just built is used all the same (one line on stderr says it is not
    cached, and why); nothing half-written is left to be picked up by the next run."""
    import shared.atomic
    from kernels.cache import kernel_for
    from tests.conftest import ring_track

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    track = ring_track(3.0, 1.6)
    monkeypatch.setattr(shared.atomic.os, "fsync", full)
    kernel = kernel_for(track, cache=tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not cached" in err[0] and "No space left on device" in err[0], err
    assert kernel.safe_states > 0 and not list(tmp_path.iterdir())
    monkeypatch.undo()
    kernel_for(track, cache=tmp_path)                  # the disk has room again: built and cached
    assert len(list(tmp_path.glob("*.kernel"))) == 1


def test_a_failed_atomic_write_names_the_target_and_keeps_the_error(tmp_path):
    from shared.atomic import write_atomic

    def fail(f):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError) as e:
        write_atomic(tmp_path / "summary.json", fail)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "summary.json")
    with pytest.raises(PermissionError):          # the same kind of error, for callers that catch it
        write_atomic(tmp_path / "x", lambda f: (_ for _ in ()).throw(PermissionError(errno.EACCES, "denied")))


# ---------------------------------------------------------------- policy files
def _weights():
    from shared.policy import PolicyWeights, layer_names, mlp_architecture

    arch = mlp_architecture()
    return PolicyWeights(1, arch, {n: np.zeros(s, np.float32) for n, s in layer_names(arch)})


def _arrays(path: Path) -> dict:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.parametrize("damage, says", [
    (lambda p: p.write_text("a text file\n"), "not a policy file (an .npz archive written by viable train)"),
    (lambda p: p.write_bytes(b""), "not a policy file (an .npz archive written by viable train): the file is empty"),
    (lambda p: p.write_bytes(p.read_bytes()[:2000]), "truncated or damaged archive"),
    (lambda p: np.savez(p, weights=np.zeros(3)), "an .npz archive, but not a policy file"),
    (lambda p: np.savez(p, **{k: v for k, v in _arrays(p).items() if k != "l1.bias"}), "no array l1.bias"),
    (lambda p: np.savez(p, **{**_arrays(p), "l0.weight": np.zeros((5, 5), np.float32)}),
     "l0.weight: shape (5, 5), expected (100, 20)"),
    (lambda p: np.savez(p, **{**_arrays(p), "l0.bias": np.array(["x"] * 100)}), "l0.bias: <U1 values"),
    (lambda p: np.savez(p, **{**_arrays(p), "l0.bias": np.array([None] * 100, dtype=object)}),
     "an array holds Python objects (not loaded)"),
    (lambda p: np.savez(p, **{**_arrays(p), "header": np.array("{")}), "its header is not JSON"),
])
def test_a_file_that_is_not_a_policy_says_what_it_is_not(capsys, tmp_path, damage, says):
    from shared.policy import save_policy

    path = tmp_path / "policy.npz"
    save_policy(path, _weights())
    damage(path)
    line = refused(capsys, "eval", "--policy", path, "--laps", "1", says=says)
    assert line.startswith(f"viable eval: error: {path}: ") and "pickle" not in line


def test_a_run_directory_without_a_policy_says_so(capsys, tmp_path):
    refused(capsys, "eval", "--policy", tmp_path, says=f"{tmp_path}: no policy.npz in this folder")


# ---------------------------------------------------------------- zenoh configs
def test_a_truncated_zenoh_config_names_the_file(capsys, tmp_path):
    cut = tmp_path / "laptop.json5"
    cut.write_text(Path(LAPTOP).read_text()[:-60])
    line = refused(capsys, "learner", "--config", cut, says=str(cut))
    assert "truncated?" in line


# ---------------------------------------------------------------- friction
def test_the_status_line_in_a_log_names_its_numbers(capsys):
    from viable.commands.common import Status

    with Status("learner", unit="update", every_s=0.0) as status:
        status.update(1200, stored=5000, version=3)
    with Status("train", total=3000, every_s=0.0) as status:
        status.update(300, laps=1)
    err = capsys.readouterr().err.splitlines()
    assert err == ["learner: updates=1200 stored=5000 version=3", "train: steps=300/3000 laps=1"]


def test_eval_says_no_lap_completed_and_plots_a_legend(capsys, tmp_path):
    from shared.policy import save_policy

    save_policy(tmp_path / "policy.npz", _weights())          # steers 0: straight into the first wall
    rc, out, err = viable(capsys, "eval", "--policy", tmp_path, "--laps", "1", "--plot", tmp_path / "p.png")
    assert rc == 0, err
    assert "0/1 laps" in out and "no lap completed" in out and "None" not in out
    assert (tmp_path / "p.png").stat().st_size > 0


def test_every_command_has_help(capsys):
    from viable.cli import COMMANDS

    for name in COMMANDS:
        rc, out, _ = viable(capsys, name, "--help")
        assert rc == 0 and out.startswith(f"usage: viable {name}"), name
    for action in ("build", "check", "show"):
        rc, out, _ = viable(capsys, "kernel", action, "--help")
        assert rc == 0 and f"usage: viable kernel {action}" in out
