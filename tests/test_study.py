"""Resumable studies (lrmpc_jax.study via monte_carlo(out=, resume=)): resume equality, refused
manifests, unwritable/full folders refused before any compute, and a study SIGKILLed mid-run
and resumed equal to an uninterrupted run with no finished chunk recomputed."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import study

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _study_worker as SW

N, STEPS, CHUNK = SW.N_RUNS, SW.STEPS, SW.CHUNK
N_CHUNKS = -(-N // CHUNK)


@pytest.fixture(scope="module")
def ctrl():
    return lj.LRMPC(lj.paper_problem())


@pytest.fixture(scope="module")
def key():
    return jax.random.PRNGKey(SW.SEED)


@pytest.fixture(scope="module")
def reference(ctrl, key):
    """The uninterrupted in-memory run (same chunks: the same compiled program)."""
    return lj.monte_carlo(ctrl, key, n_runs=N, steps=STEPS, chunk_size=CHUNK)


def _run(ctrl, key, out, **kw):
    return lj.monte_carlo(ctrl, key, n_runs=kw.pop("n_runs", N), steps=kw.pop("steps", STEPS),
                          chunk_size=kw.pop("chunk_size", CHUNK), out=str(out), progress=False, **kw)


def _assert_same(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _log(out):
    with open(os.path.join(out, study.LOG)) as f:
        return [json.loads(line) for line in f]


def _computed(out):
    return [r["index"] for r in _log(out) if r["event"] == "chunk"]


def test_study_and_resume_equal_in_memory_run(ctrl, key, reference, tmp_path):
    out = tmp_path / "s"
    a = _run(ctrl, key, out)
    _assert_same(a, reference)
    assert sorted(_computed(out)) == list(range(N_CHUNKS))
    files = sorted(p for p in os.listdir(out) if p.startswith("chunk_"))
    assert files == [f"chunk_{i:06d}.npz" for i in range(N_CHUNKS)]
    # resume of a finished study: nothing computed, same result
    mtimes = {f: os.stat(out / f).st_mtime_ns for f in files}
    b = _run(ctrl, key, out, resume=True)
    _assert_same(b, reference)
    assert sorted(_computed(out)) == list(range(N_CHUNKS))
    # lose two chunks: only those are computed again
    os.unlink(out / files[1])
    os.unlink(out / files[-1])
    c = _run(ctrl, key, out, resume=True)
    _assert_same(c, reference)
    assert sorted(_computed(out)) == sorted(list(range(N_CHUNKS)) + [1, N_CHUNKS - 1])
    for f in (files[0], files[2]):
        assert os.stat(out / f).st_mtime_ns == mtimes[f]
    # summaries only: the trajectories are not stored
    s = _run(ctrl, key, tmp_path / "summary", gather="summary")
    assert s.x is None and s.info is None
    np.testing.assert_array_equal(np.asarray(s.rms_error), np.asarray(reference.rms_error))
    man, st = study.load_study(str(out))
    assert man["n_runs"] == N and st == {"chunks": N_CHUNKS, "finished": N_CHUNKS}


def test_mismatched_manifest_refused(ctrl, key, tmp_path):
    out = tmp_path / "s"
    _run(ctrl, key, out, n_runs=3)
    with pytest.raises(ValueError, match="resume=True"):
        _run(ctrl, key, out, n_runs=3)
    with pytest.raises(ValueError, match="'key' differs"):
        _run(ctrl, jax.random.PRNGKey(99), out, n_runs=3, resume=True)
    with pytest.raises(ValueError, match="'n_runs' differs"):
        _run(ctrl, key, out, n_runs=5, resume=True)
    with pytest.raises(ValueError, match="'noise_std' differs"):
        _run(ctrl, key, out, n_runs=3, noise_std=0.2, resume=True)
    with pytest.raises(ValueError, match="'controller_hash' differs"):
        _run(lj.LRMPC(lj.paper_problem(), search="golden"), key, out, n_runs=3, resume=True)
    with pytest.raises(ValueError, match="'controller' differs"):
        _run(lj.NMPC(lj.paper_problem()), key, out, n_runs=3, resume=True)
    with pytest.raises(ValueError, match="'thetas_hash' differs"):
        th = np.asarray(lj.draw_parameters(ctrl.prob, key, 3, 0.3)) * 1.01
        lj.monte_carlo(ctrl, key, thetas=th, steps=STEPS, chunk_size=CHUNK, out=str(out), resume=True, progress=False)
    assert sorted(_computed(out)) == [0, 1]  # nothing was mixed in


def test_unwritable_or_full_folder_refused_before_compute(ctrl, key, tmp_path, monkeypatch):
    import lrmpc_jax.montecarlo as mc_mod

    real = mc_mod._run_batch_jit

    def no_compute(*a, **k):
        raise AssertionError("computed before the folder was checked")

    no_compute.eval_shape = real.eval_shape  # shapes only (the size estimate): allowed

    monkeypatch.setattr(mc_mod, "_run_batch_jit", no_compute)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="`out`: cannot create"):
        _run(ctrl, key, blocker / "study")
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode: fail the probe file instead
            real_open = open

            def failing_open(path, *a, **k):
                if ".tmp-probe" in os.fspath(path):
                    raise PermissionError(13, "Permission denied", os.fspath(path))
                return real_open(path, *a, **k)

            monkeypatch.setattr("builtins.open", failing_open)
        with pytest.raises(ValueError, match="not writable"):
            _run(ctrl, key, ro)
    finally:
        monkeypatch.undo()
        os.chmod(ro, 0o700)
    monkeypatch.setattr(mc_mod, "_run_batch_jit", no_compute)
    monkeypatch.setattr(study.shutil, "disk_usage", lambda p: type("U", (), {"free": 1 << 20})())
    with pytest.raises(ValueError, match="free space"):
        _run(ctrl, key, tmp_path / "full")
    assert not [p for p in os.listdir(tmp_path / "full") if p.startswith(("chunk_", ".tmp-"))]


def test_sigkill_mid_study_then_resume(ctrl, key, reference, tmp_path):
    out = tmp_path / "killed"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "_study_worker.py"), str(out), "3"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (out / study.LOG).exists() or not _computed(out):
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the study child wrote no chunk in time"
            time.sleep(0.05)
        time.sleep(0.2)  # mid-run: the child sleeps 3 s after each chunk
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    before = {p: os.stat(out / p) for p in os.listdir(out) if p.startswith("chunk_")}
    assert 1 <= len(before) < N_CHUNKS
    first_run = _computed(out)
    assert sorted(first_run) == sorted(int(p[6:12]) for p in before)
    res = _run(ctrl, key, out, resume=True)
    _assert_same(res, reference)  # the result of an uninterrupted run
    computed = _computed(out)
    assert sorted(computed) == list(range(N_CHUNKS))  # every chunk computed exactly once overall
    for p, st in before.items():  # the chunks finished before the kill were not rewritten
        assert os.stat(out / p).st_mtime_ns == st.st_mtime_ns and os.stat(out / p).st_ino == st.st_ino
    assert not [p for p in os.listdir(out) if p.startswith(".tmp-")]
    for i in range(N_CHUNKS):  # every chunk file is complete and readable
        with np.load(out / f"chunk_{i:06d}.npz") as z:
            assert int(z["stop"]) - int(z["start"]) == min(CHUNK, N - CHUNK * i)
