"""Compiling the kernels on an empty cache in two processes (tsm_sim.compiling) gives the kernels, and the
bits, that one process gives."""

import json
import os
import subprocess
import sys

from tsm_sim import compiling
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

COLD = (
    "import hashlib, json, sys\n"
    "import numpy as np\n"
    "from tsm_sim import compiling\n"
    "from tsm_sim.scene import Scene\n"
    "from tsm_sim.simulator import Simulator, _warm_up_scene, warm_up\n"
    "warm_up()\n"
    "sigs = compiling.kernel_signatures(Simulator(_warm_up_scene()).chunk_args())\n"
    "kinds = {n: [list(map(str, s)) == list(map(str, sigs[n])) for s in compiling.kernel(n).signatures]\n"
    "         for n in sigs}\n"
    "hits = {n: sum(compiling.kernel(n).stats.cache_hits.values()) for n in compiling.ASIDE}\n"
    "s = Simulator(Scene.defaults()); s.advance(0.6)\n"
    "st = s.state\n"
    "h = hashlib.sha1(b''.join(np.ascontiguousarray(a).tobytes() for a in (st.pid, st.pos, st.vel, st.omg)))\n"
    "print(json.dumps(dict(kinds=kinds, aside_hits=hits, rows=len(st), state=h.hexdigest(),\n"
    "                      timeline=compiling.timeline)))\n"
)


def _cold(tmp_path, name, **env):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / name), **env)
    r = subprocess.run([sys.executable, "-c", COLD], capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_every_kernel_named_has_a_signature():
    # the types themselves are checked against numba's own typing in the cold compiles below
    sim = Simulator(Scene.defaults().with_changes({"feed.mode": "batch"}))
    sigs = compiling.kernel_signatures(sim.chunk_args())
    assert set(compiling.LEAF_KERNELS) | set(compiling.OUTSIDE_LOOP) | set(compiling.ASIDE) | {"run_chunk"} == set(sigs)
    assert not set(compiling.LEAF_KERNELS) & set(compiling.ASIDE)
    for name in sigs:
        assert compiling.kernel(name).py_func.__name__ == name


def test_a_warm_cache_starts_no_second_process():
    warm_up()
    sim = Simulator(Scene.defaults().with_changes({"feed.mode": "batch"}))
    assert len(sim.state) >= 2
    assert compiling.compile_kernels(sim.chunk_args(), parallel=True) is False


def test_two_processes_compile_each_kernel_once_and_give_the_same_bits(tmp_path):
    # an empty cache: the second process's kernels come from its cache into this one (a cache hit each),
    # each kernel has one compiled variant, of the types kernel_signatures names (a named type that
    # differed from numba's own typing of the call inside its caller would compile a second variant);
    # the one-process compile gives the same run
    two = _cold(tmp_path, "two")
    one = _cold(tmp_path, "one", TSM_PARALLEL_COMPILE="0")
    assert two["aside_hits"] == {name: 1 for name in compiling.ASIDE}
    assert one["aside_hits"] == {name: 0 for name in compiling.ASIDE}
    for res in (one, two):
        assert all(v == [True] for v in res["kinds"].values()), res["kinds"]
    assert one["rows"] > 50
    assert (two["rows"], two["state"]) == (one["rows"], one["state"])
    # the compile's timeline: each part, in order, within the whole
    for res in (one, two):
        tl = res["timeline"]
        assert set(tl) == {"here_s", "aside_wait_s", "run_chunk_s", "total_s"}, tl
        assert min(tl.values()) >= 0.0 and tl["here_s"] > 0.0 and tl["run_chunk_s"] > 0.0, tl
        assert tl["here_s"] + tl["aside_wait_s"] + tl["run_chunk_s"] <= tl["total_s"] + 1e-9, tl
