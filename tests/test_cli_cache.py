"""The command line's persistent compilation cache folder and its compile counter."""

import os
import stat
import sys

import jax
import jax.numpy as jnp
import pytest

import lrmpc_jax
from lrmpc_jax.app import cli
from lrmpc_jax.app.compile_stats import CompileStats


@pytest.mark.parametrize("off", ["off", "OFF", "0", "none", "false", "no", ""])
def test_cache_off(monkeypatch, off):
    monkeypatch.setenv("LRMPC_CACHE_DIR", off)
    assert cli.compilation_cache_dir() is None


def test_cache_folder_is_keyed_by_versions(monkeypatch, tmp_path):
    monkeypatch.setenv("LRMPC_CACHE_DIR", str(tmp_path))
    path = cli.compilation_cache_dir()
    assert os.path.dirname(path) == str(tmp_path)
    leaf = os.path.basename(path)
    import jaxlib

    for part in (lrmpc_jax.__version__, jax.__version__, jaxlib.__version__):
        assert part in leaf


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="XDG layout is the Linux/Unix default")
def test_default_root_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv("LRMPC_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.default_cache_root() == os.path.join(str(tmp_path), "lrmpc_jax")
    assert cli.compilation_cache_dir().startswith(os.path.join(str(tmp_path), "lrmpc_jax") + os.sep)
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cli.default_cache_root() == os.path.join(os.path.expanduser("~"), ".cache", "lrmpc_jax")


@pytest.mark.skipif(os.name == "nt" or (hasattr(os, "geteuid") and os.geteuid() == 0),
                    reason="needs POSIX permissions and a non-root user")
def test_unwritable_cache_runs_uncached(monkeypatch, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        monkeypatch.setenv("LRMPC_CACHE_DIR", str(ro))
        assert cli._enable_compilation_cache() is None
        assert "not writable" in capsys.readouterr().err
    finally:
        ro.chmod(stat.S_IRWXU)


def test_compile_stats_counts_new_programs():
    """A fresh jitted function compiled at two shapes adds two programs under its name; calling it
    again at a known shape adds none."""
    stats = CompileStats.start()

    def fresh_function_for_the_counter(x):
        return jnp.tanh(x) * 3.0

    f = jax.jit(fresh_function_for_the_counter)
    a3, a4, b3 = jnp.ones(3), jnp.ones(4), jnp.zeros(3)  # created (and their programs compiled) beforehand
    jax.block_until_ready((a3, a4, b3))
    n0 = stats.programs
    f(a3).block_until_ready()
    f(a4).block_until_ready()
    n1 = stats.programs
    f(b3).block_until_ready()
    assert n1 - n0 == 2
    assert stats.programs == n1
    names = {row["function"]: row["programs"] for row in stats.snapshot(top=10_000)["top_functions"]}
    assert names["jit(fresh_function_for_the_counter)"] == 2


def test_cache_under_a_file_runs_uncached(monkeypatch, tmp_path, capsys):
    """A cache path that cannot be a folder (below a regular file; fails for root too)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    monkeypatch.setenv("LRMPC_CACHE_DIR", str(blocker / "cache"))
    assert cli._enable_compilation_cache() is None
    assert "not writable" in capsys.readouterr().err
