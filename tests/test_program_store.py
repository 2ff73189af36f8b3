"""lrmpc_jax.program_store: compiled programs kept across processes, bit-for-bit the plain jitted
calls, keyed by a description of everything that shapes the program."""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import program_store as ps

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _store_worker


@pytest.fixture(autouse=True)
def _fresh_store():
    """Each test starts with the store off and nothing loaded in memory, and leaves it so."""
    ps.disable()
    ps._MEMORY.clear()
    yield
    ps.disable()
    ps._MEMORY.clear()


def _worker(store, out):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, os.path.join(HERE, "_store_worker.py"), str(store), str(out)], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(np.load(out))


def test_stored_programs_load_in_a_new_process_bit_for_bit(tmp_path):
    """Process 1 compiles and stores, process 2 loads every program (no compiling) and both give
    exactly the numbers of plain jitted calls made here with the store off. The LRMPC's programs
    call LAPACK (eigh), whose kernels a loaded program needs set up first (a crash otherwise)."""
    ps.disable()
    plain = _store_worker.run_all()
    store = tmp_path / "store"
    first = _worker(store, tmp_path / "a.npz")
    second = _worker(store, tmp_path / "b.npz")
    n = 4  # two closed loops, a solve, a Monte-Carlo batch
    assert int(first["stats_stored"]) == n and int(first["stats_loaded"]) == 0
    assert int(second["stats_loaded"]) == n and int(second["stats_stored"]) == 0
    assert int(second["stats_uncacheable"]) == 0 and int(second["stats_errors"]) == 0
    assert len(list(store.glob("*.program"))) == n
    for k, v in plain.items():
        np.testing.assert_array_equal(first[k], v, err_msg=k)
        np.testing.assert_array_equal(second[k], v, err_msg=k)


def test_unreadable_file_is_a_miss_and_is_rewritten(tmp_path):
    prob = lj.paper_problem()
    c = lj.NMPC(prob)
    call = functools.partial(lj.simulate, c, prob.x0, 0.7, 25.0, steps=2, noise_std=0.0)
    ps.disable()
    ref = np.asarray(call().u)
    ps.enable(str(tmp_path))
    try:
        before = ps.stats()
        np.testing.assert_array_equal(np.asarray(call().u), ref)
        (f,) = tmp_path.glob("*.program")
        ps._MEMORY.clear()
        f.write_bytes(b"not a program")
        np.testing.assert_array_equal(np.asarray(call().u), ref)
        after = ps.stats()
        assert after["errors"] == before["errors"] + 1
        assert after["stored"] == before["stored"] + 2
        ps._MEMORY.clear()
        np.testing.assert_array_equal(np.asarray(call().u), ref)  # the rewritten file loads
        assert ps.stats()["loaded"] == after["loaded"] + 1
    finally:
        ps.disable()


def test_store_is_not_used_inside_a_transformation(tmp_path):
    prob = lj.paper_problem()
    c = lj.NMPC(prob)
    ps.enable(str(tmp_path))
    try:
        f = jax.jit(lambda x0: lj.simulate(c, x0, 0.7, 25.0, steps=2, noise_std=0.0).u)
        u = f(prob.x0)
    finally:
        ps.disable()
    assert not list(tmp_path.glob("*.program"))
    np.testing.assert_array_equal(np.asarray(u), np.asarray(lj.simulate(c, prob.x0, 0.7, 25.0, steps=2,
                                                                         noise_std=0.0).u))


def test_key_separates_static_arguments_and_shapes(tmp_path):
    prob = lj.paper_problem()
    c = lj.NMPC(prob)
    ps.enable(str(tmp_path))
    try:
        lj.simulate(c, prob.x0, 0.7, 25.0, steps=2, noise_std=0.0)
        lj.simulate(c, prob.x0, 0.7, 25.0, steps=3, noise_std=0.0)  # another static argument
        lj.simulate(c, prob.x0, 0.7, 25.0, steps=2, noise_std=0.0, fallback="unconverged")
        lj.simulate(c, prob.x0, 0.7, 25.0, steps=2, noise_std=0.3)  # same program: traced number
        lj.monte_carlo(c, jax.random.PRNGKey(0), n_runs=2, steps=2)
        lj.monte_carlo(c, jax.random.PRNGKey(1), n_runs=2, steps=2)  # same program: traced draws
        lj.monte_carlo(c, jax.random.PRNGKey(0), n_runs=2, steps=2, fast_compile=True)  # other compiler options
    finally:
        ps.disable()
    assert len(list(tmp_path.glob("*.program"))) == 5


def _closure(k):
    def f(x):
        return jnp.sin(x) * k
    return f


GLOBAL_SCALE = 2.0


def _reads_global(x):
    return x * GLOBAL_SCALE


class _Opaque:
    pass


def test_describe_is_by_value():
    d = ps.describe
    assert d(_closure(2.0)) == d(_closure(2.0))  # two closures, the same code and contents
    assert d(_closure(2.0)) != d(_closure(3.0))
    assert d(np.arange(3.0)) == d(np.arange(3.0)) != d(np.arange(3.0) + 1)
    assert d((1, 2.0, "a")) != d((1, 2, "a"))  # 2.0 and 2 are different static data
    assert d({"a": 1, "b": 2}) == d({"b": 2, "a": 1})
    assert d((Ellipsis, slice(1, 3))) != d((Ellipsis, slice(1, 4)))
    assert d(functools.partial(_reads_global, 1.0)) != d(functools.partial(_reads_global, 2.0))
    assert d(lj.DayNightLight()) != d(lj.DayNightLight(amplitude=100.0))
    assert "jax.numpy" in d(jnp.sin) or "jax" in d(jnp.sin)
    with pytest.raises(ps.Uncacheable):
        d(_Opaque())


def test_describe_follows_the_globals_a_function_reads(monkeypatch):
    a = ps.describe(_reads_global)
    monkeypatch.setattr(sys.modules[__name__], "GLOBAL_SCALE", 3.0)
    assert ps.describe(_reads_global) != a


def test_uncacheable_static_data_runs_plain(tmp_path):
    """A static argument without a stable description (an opaque callable) is run as a plain
    jitted call and counted, never stored."""
    prob = lj.paper_problem()
    c = lj.NMPC(prob)

    class Light:  # a plain callable object: static, no stable description
        def __call__(self, t):
            return 400.0 + 0.0 * t

    ps.enable(str(tmp_path))
    try:
        n0 = ps.stats()["uncacheable"]
        u = lj.simulate(c, prob.x0, 0.7, 25.0, steps=2, noise_std=0.0, light=Light()).u
        assert ps.stats()["uncacheable"] == n0 + 1
    finally:
        ps.disable()
    assert not list(tmp_path.glob("*.program"))
    assert np.all(np.isfinite(np.asarray(u)))


def test_a_stored_program_that_fails_its_first_call_is_replaced(tmp_path):
    """A file that loads but whose executable does not fit the call (here: the closed loop of
    2 samples filed under the key of the 3-sample one) fails on its first call inside the store,
    which deletes it, compiles the call and rewrites the file; the caller gets the right numbers."""
    import pickle

    prob = lj.paper_problem()
    c = lj.NMPC(prob)

    def run(steps):
        return np.asarray(lj.simulate(c, prob.x0, 0.7, 25.0, steps=steps, noise_std=0.0).u)

    ref3 = run(3)
    ps.enable(str(tmp_path))
    run(2)
    (f2,) = tmp_path.glob("*.program")
    run(3)
    (f3,) = set(tmp_path.glob("*.program")) - {f2}
    fmt, text3, _, _ = pickle.loads(f3.read_bytes())
    _, _, blob2, skel2 = pickle.loads(f2.read_bytes())
    f3.write_bytes(pickle.dumps((fmt, text3, blob2, skel2)))
    ps._MEMORY.clear()
    before = ps.stats()
    np.testing.assert_array_equal(run(3), ref3)
    after = ps.stats()
    assert after["errors"] == before["errors"] + 1 and after["stored"] == before["stored"] + 1
    assert pickle.loads(f3.read_bytes())[2] != blob2  # rewritten with the right program


def test_pruning_keeps_the_folder_under_its_limit(tmp_path, monkeypatch):
    prob = lj.paper_problem()
    c = lj.NMPC(prob)
    ps.enable(str(tmp_path))
    for steps in (2, 3):
        lj.simulate(c, prob.x0, 0.7, 25.0, steps=steps, noise_std=0.0)
    sizes = sorted(f.stat().st_size for f in tmp_path.glob("*.program"))
    assert len(sizes) == 2
    monkeypatch.setenv("LRMPC_PROGRAM_STORE_MAX_MB", str(1.5 * sizes[-1] / 2**20))  # room for one program
    lj.simulate(c, prob.x0, 0.7, 25.0, steps=4, noise_std=0.0)
    left = list(tmp_path.glob("*.program"))
    assert len(left) == 1  # the newest (4 samples) is kept, the two older ones deleted
    ps._MEMORY.clear()
    before = ps.stats()["loaded"]
    lj.simulate(c, prob.x0, 0.7, 25.0, steps=4, noise_std=0.0)
    assert ps.stats()["loaded"] == before + 1


def test_fresh_compiles_overlap_across_threads_and_restore_the_cache_read():
    """Two threads compiling into the store at once (``lrmpc reproduce`` compiles two controllers'
    programs side by side): both run inside the no-cache-read hook at the same time (no lock
    serialises them), and JAX's own ``_cache_read`` is back when the last one leaves."""
    import threading

    from jax._src import compiler

    original = compiler._cache_read
    barrier = threading.Barrier(2, timeout=20)  # a lock held across the hook would time out here
    inside = []

    def work():
        with ps._fresh_compile():
            barrier.wait()
            inside.append(compiler._cache_read is not original)
            barrier.wait()

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert inside == [True, True]
    assert compiler._cache_read is original
