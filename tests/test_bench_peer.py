"""The peer and throughput benchmarks' set-up: lattice, matched LIGGGHTS coefficients, scaled boxes; the
kernel A/B benchmark's input checks.

The timed runs themselves are benchmarks (bench/), never tests; LIGGGHTS is not needed here.
"""

import math

import numpy as np
import pytest

from bench import peer_liggghts as pl
from bench.throughput import box_for
from tsm_sim.contact import damping_coefficient, zeta_from_restitution
from tsm_sim.simulator import Simulator


def test_lattice_is_the_peer_scenes():
    pos = pl.lattice()
    assert pos.shape == (3375, 3)
    assert pos.min() == pytest.approx(0.011) and pos.max() == pytest.approx(0.011 + 14 * 0.022)
    d = np.linalg.norm(pos[1] - pos[0])
    assert d == pytest.approx(0.022)
    assert pl.lattice((4, 4, 4), count=50).shape == (50, 3)


def test_our_scene_uses_the_shared_law():
    sim = Simulator(pl.our_scene(pl.lattice((3, 3, 2))))
    c = sim.contact
    assert c.kp == c.kw == pl.K and c.mup == c.muw == pl.MU
    assert c.law_p[0] == c.law_w[0] == zeta_from_restitution(pl.E)
    assert sim.solver.skin == pytest.approx(pl.SKIN) and sim.dt == pl.DT
    assert sim.geometry.box == pl.BOX
    # the lattice is shifted into the centred box
    assert sim.state.pos[:, 0].min() == pytest.approx(-0.17 + 0.011)


def test_liggghts_damping_matches_ours():
    """LIGGGHTS hooke/stiffness: F = kn delta - m* gamman v_n; ours c = 2 zeta sqrt(k m*)."""
    c = pl.liggghts_coefficients()
    m = c["mass"]
    z = zeta_from_restitution(pl.E)
    assert m / 2 * c["gamman_pair"] == pytest.approx(damping_coefficient(z, pl.K, m / 2), rel=1e-14)
    assert m * c["gamman_wall"] == pytest.approx(damping_coefficient(z, pl.K, m), rel=1e-14)
    # tangential: equal to ours for a contact carrying one particle's weight, mu m g / v_reg
    assert m / 2 * c["gammat_pair"] == pytest.approx(pl.MU * m * pl.G / 0.01)
    assert m * c["gammat_wall"] == pytest.approx(pl.MU * m * pl.G / 0.01)


def test_liggghts_case_files(tmp_path):
    pos = pl.lattice((2, 2, 2))
    path = pl.write_liggghts_case(tmp_path, pos, ranks=2)
    text = path.read_text()
    for part in (
        "pair_style gran model hooke/stiffness tangential no_history",
        "fix integr all nve/sphere",
        "primitive type 2 zplane 0.0",
        "primitive type 2 xplane 0.34",
        "primitive type 2 yplane 0.34",
        "timestep 2e-05",
        "run 5714",
        "processors 2 1 1",
        "neighbor 0.004 bin",
    ):
        assert part in text, part
    assert "zplane 1.2" not in text  # open top
    assert "run 0" in (tmp_path / "in.setup").read_text()
    data = (tmp_path / "box.data").read_text().splitlines()
    assert "8 atoms" in data and data[-1].split()[:4] == ["8", "1", "0.02", "2500.0"]
    assert pl.liggghts_command("liggghts", 2)[:5] == ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", "2"]


@pytest.mark.parametrize("n", [1000, 3500, 10000, 30000, 100000])
def test_throughput_boxes_keep_the_bed_height(n):
    (nx, ny, nz), (lx, ly, lz) = box_for(n)
    assert nx == ny and nx * ny * nz >= n and nx * ny * (nz - 1) < n
    assert 13 <= nz <= 16  # 15 layers give or take the rounding
    assert lx == ly == pytest.approx(0.022 * nx + 0.01) and lz == 1.2
    assert box_for(3375) == ((15, 15, 15), (pytest.approx(0.34), pytest.approx(0.34), 1.2))
    assert math.isclose(box_for(3375)[1][0], 0.34)


def test_static_column_top():
    m = pl.liggghts_coefficients()["mass"]
    assert pl.static_column_top() == pytest.approx(0.3 - 120 * m * pl.G / pl.K)


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--baseline", "/nonexistent"], "--baseline /nonexistent"),
        (["--baseline", ".", "--rounds", "0"], "--rounds 0: allowed 1 to 10000"),
        (["--baseline", ".", "--scene", "box", "--state", "s.npz"], "--state"),
        (["--baseline", ".", "--state", "/nonexistent.npz"], "--state /nonexistent.npz: no such file"),
        (["--baseline", ".", "--scene", "box", "--at", "5"], "--at 5.0: allowed 0 to 1 simulated seconds"),
    ],
)
def test_kernels_ab_refuses_bad_input_before_work(argv, says, capsys):
    from bench import kernels_ab

    with pytest.raises(SystemExit) as e:
        kernels_ab.main(argv)
    assert e.value.code == 2
    assert says in capsys.readouterr().err
