"""Friction map: per-axle ice patches, the fixed-size jax packing, the CLI parser, the road plot."""

import numpy as np
import pytest

import drifteval  # noqa: F401  (float64 for jax)
from drifteval.scenario.friction import (
    MAX_PATCHES,
    FrictionMap,
    IcePatch,
    from_spec_strings,
    mu_at_jax,
    paper_s2_patches,
    validate_on_road,
)
from drifteval.scenario.road import paper_road


def test_paper_values():
    fmap = FrictionMap(patches=paper_s2_patches())
    assert fmap.base_mu == 0.4
    assert [(p.axle, p.start_m, p.length_m, p.mu) for p in fmap.patches] == [
        ("front", 147.0, 10.0, 0.1),
        ("rear", 415.0, 10.0, 0.1),
        ("both", 600.0, 10.0, 0.1),
    ]
    validate_on_road(fmap, paper_road())


def test_per_axle_inside_outside_and_edges():
    fmap = FrictionMap(patches=(IcePatch("front", 100.0, 10.0), IcePatch("rear", 200.0, 5.0, 0.2)))
    s = np.array([99.999, 100.0, 105.0, 109.999, 110.0, 200.0, 204.9, 205.0])
    assert np.allclose(fmap.mu_front(s), [0.4, 0.1, 0.1, 0.1, 0.4, 0.4, 0.4, 0.4])
    assert np.allclose(fmap.mu_rear(s), [0.4, 0.4, 0.4, 0.4, 0.4, 0.2, 0.2, 0.4])
    assert fmap.mu_at(100.0, "front") == 0.1 and fmap.mu_at(100.0, "rear") == 0.4


def test_both_acts_on_both_axles():
    fmap = FrictionMap(patches=(IcePatch("both", 600.0, 10.0),))
    s = np.linspace(590.0, 620.0, 301)
    assert np.array_equal(fmap.mu_front(s), fmap.mu_rear(s))
    assert np.all(fmap.mu_front(s)[(s >= 600.0) & (s < 610.0)] == 0.1)


def test_overlap_takes_lowest():
    fmap = FrictionMap(patches=(IcePatch("rear", 0.0, 20.0, 0.2), IcePatch("both", 10.0, 20.0, 0.1),
                                IcePatch("rear", 15.0, 2.0, 0.8)))
    assert fmap.mu_rear(5.0) == 0.2
    assert fmap.mu_rear(12.0) == 0.1
    assert fmap.mu_rear(16.0) == 0.1  # the grippier 0.8 patch does not override ice
    assert fmap.mu_front(5.0) == 0.4


def _random_map(rng, n):
    axles = ("front", "rear", "both")
    patches = tuple(
        IcePatch(
            axles[rng.integers(3)], rng.uniform(0, 90), rng.uniform(0.5, 20), rng.uniform(0.05, 1.0)
        )
        for _ in range(n)
    )
    return FrictionMap(base_mu=rng.uniform(0.2, 1.0), patches=patches)


def test_jax_matches_numpy():
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(1)
    f = jax.jit(mu_at_jax)
    s = np.concatenate([np.linspace(-5.0, 120.0, 2501), rng.uniform(0, 110, 500)])
    for n in (0, 1, 3, 8):
        fmap = _random_map(rng, n)
        arrays = fmap.to_arrays()
        # Include the exact patch edges, where the step must be on the same side.
        grid = np.concatenate([s] + [[p.start_m, p.end_m] for p in fmap.patches])
        for front, name in ((1.0, "front"), (0.0, "rear"), (True, "front"), (False, "rear")):
            got = np.asarray(f(arrays, jnp.asarray(grid), front))
            assert np.array_equal(got, fmap.mu_at(grid, name)), (n, name)
        assert float(f(arrays, 50.0, 1.0)) == float(fmap.mu_front(50.0))


def test_padding_is_fixed_size_and_compiles_once():
    import jax

    traces = []

    @jax.jit
    def f(arrays, s):
        traces.append(1)
        return mu_at_jax(arrays, s, 1.0)

    for n in (0, 2, 8):
        arrays = _random_map(np.random.default_rng(n), n).to_arrays()
        assert all(np.shape(a) == (MAX_PATCHES,) for a in arrays[1:])
        assert arrays.start.dtype == np.float64
        f(arrays, 1.0)
    assert len(traces) == 1
    with pytest.raises(ValueError, match="9 patches"):
        _random_map(np.random.default_rng(0), 9).to_arrays()


def test_patch_validation():
    with pytest.raises(ValueError, match="axle"):
        IcePatch("middle", 0.0, 10.0)
    with pytest.raises(ValueError, match="length_m"):
        IcePatch("front", 0.0, 0.0)
    with pytest.raises(ValueError, match="length_m"):
        IcePatch("front", 0.0, -1.0)
    with pytest.raises(ValueError, match="mu"):
        IcePatch("front", 0.0, 1.0, mu=0.0)
    with pytest.raises(ValueError, match="mu"):
        IcePatch("front", 0.0, 1.0, mu=2.0)


def test_parser_accepts_good_strings():
    patches = from_spec_strings(["front:147:10", "rear:415:12.5:0.15", " Both : 600 : 8 "], mu=0.12)
    assert patches == (
        IcePatch("front", 147.0, 10.0, 0.12),
        IcePatch("rear", 415.0, 12.5, 0.15),
        IcePatch("both", 600.0, 8.0, 0.12),
    )
    assert from_spec_strings("rear:415:10") == (IcePatch("rear", 415.0, 10.0),)
    assert from_spec_strings([]) == ()


@pytest.mark.parametrize(
    "bad",
    ["front:147", "front:147:10:0.1:9", "left:147:10", "front:abc:10", "front:147:-3",
     "front:147:10:0", "front:147:10:nan", "", "front::10"],
)
def test_parser_rejects_bad_strings(bad):
    with pytest.raises(ValueError) as err:
        from_spec_strings(["rear:415:10", bad])
    assert repr(bad) in str(err.value)


def test_parser_message_names_the_format():
    with pytest.raises(ValueError, match="AXLE:START_M:LENGTH_M"):
        from_spec_strings(["front:147"])
    with pytest.raises(ValueError, match="front, rear, both"):
        from_spec_strings(["left:147:10"])


def test_validate_on_road():
    road = paper_road()
    validate_on_road([IcePatch("rear", 0.0, road.length_m)], road)  # exactly the whole road
    with pytest.raises(ValueError, match="not on the road"):
        validate_on_road([IcePatch("rear", road.length_m - 5.0, 10.0)], road)
    with pytest.raises(ValueError, match="not on the road"):
        FrictionMap(patches=(IcePatch("front", -1.0, 5.0),)).validate_on_road(road)


def test_plot_road_writes_png(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from drifteval.plots.road import plot_road, save_figure

    road = paper_road()
    s = np.linspace(0.0, 800.0, 200)
    path = road.frenet_to_xy(s, np.full_like(s, road.e_ref_m))
    fig = plot_road(road, FrictionMap(patches=paper_s2_patches()), path=path)
    out = save_figure(fig, tmp_path / "sub" / "road.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert len(fig.axes) == 2
    ax_xy, ax_kappa = fig.axes
    assert ax_xy.get_aspect() == 1.0
    # One shaded band per patch on the curvature panel, one polygon per patch on the map.
    assert len(ax_kappa.patches) == 3 and len(ax_xy.patches) == 3
    svg = save_figure(fig, tmp_path / "road.svg")
    assert svg.read_text().lstrip().startswith("<?xml")
    with pytest.raises(ValueError, match=".png or .svg"):
        save_figure(fig, tmp_path / "road.pdf")
    import matplotlib.pyplot as plt

    plt.close(fig)
