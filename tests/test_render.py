import numpy as np
import pytest

from hairfield.io.render import _plain_log_colorbar, log_ticks, render_fibers

pytest.importorskip("matplotlib")


def test_log_ticks_are_1_2_5_per_decade_or_every_digit_in_a_narrow_range():
    assert log_ticks(8.0, 80.0) == [10.0, 20.0, 50.0]
    assert log_ticks(0.35, 25.0) == [0.5, 1.0, 2.0, 5.0, 10.0, 20.0]
    assert log_ticks(3.0, 4.5) == [3.0, 4.0]
    assert log_ticks(3.1, 3.2) == [3.1, 3.2]
    assert log_ticks(0.0, 1.0) == []


def test_log_colour_bar_is_labelled_with_plain_numbers():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, ax = plt.subplots()
    im = ax.imshow(np.geomspace(8, 80, 16).reshape(4, 4), norm=LogNorm(8, 80))
    cbar = fig.colorbar(im)
    _plain_log_colorbar(cbar)
    fig.canvas.draw()
    labels = [t.get_text() for t in cbar.ax.get_yticklabels()]
    assert labels == ["10", "20", "50"]
    assert all(not t.get_text() for t in cbar.ax.yaxis.get_minorticklabels())
    plt.close(fig)


def test_fibers_png_with_field_rest_state_head_and_fixed_camera(tmp_path):
    z = np.linspace(0, -0.1, 11)
    nodes = np.stack([np.stack([np.full_like(z, 0.002 * k), np.zeros_like(z), z], axis=1) for k in range(5)])
    nodes[0, -2:] = np.nan  # a shorter fiber
    values = np.geomspace(2e3, 5e4, nodes.shape[0] * nodes.shape[1]).reshape(nodes.shape[:2])
    head = (np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.05, 0.05]]), np.array([[0, 1, 2]]))
    p = tmp_path / "f.png"
    render_fibers(p, nodes, title="t", values=values, rest_nodes=nodes, head=head,
                  limits=(np.array([-0.06, -0.06, -0.12]), np.array([0.06, 0.06, 0.06])))
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_fibers_colour_scale_fixed_by_value_limits_and_labelled_plainly(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    seen = []
    real = Figure.savefig

    def keep(self, *a, **k):
        seen.append(self)
        return real(self, *a, **k)

    monkeypatch.setattr(Figure, "savefig", keep)
    z = np.linspace(0, -0.1, 11)
    nodes = np.stack([np.stack([np.full_like(z, 0.002 * k), np.zeros_like(z), z], axis=1) for k in range(5)])
    values = np.geomspace(2e3, 5e4, nodes.shape[0] * nodes.shape[1]).reshape(nodes.shape[:2])
    render_fibers(tmp_path / "f.png", nodes, values=values, value_limits=(1e3, 1e5))
    (fig,) = seen
    cax = fig.axes[-1]  # the colour bar's axes, added last
    norm = fig.axes[0].collections[-1].norm  # the front view's segments
    assert (norm.vmin, norm.vmax) == pytest.approx((1.0, 100.0))  # kV/m
    labels = [t.get_text() for t in cax.get_yticklabels()]
    assert labels == ["1", "2", "5", "10", "20", "50", "100"]


def test_panel_layout_one_row_for_a_hanging_tress_two_rows_for_a_fly_away():
    from hairfield.io.render import PANEL_HEIGHT, ROW_MAX_WIDTH, panel_layout

    # the default tress (4.4 x 19.5 cm views, 4.4 x 4.4 cm from below): one row at the full height
    (w, h), rects, cbar = panel_layout([(4.4, 19.5, False)] * 3 + [(4.4, 4.4, True)], colour_bar=True)
    assert len({round(r[1] + r[3], 6) for r in rects[:3]}) == 1 and h * rects[0][3] == pytest.approx(PANEL_HEIGHT)
    assert w == pytest.approx(11.28, abs=0.01) and h == pytest.approx(6.35)
    # a fly-away tress (17 cm wide): not one long strip, but two rows no wider than ROW_MAX_WIDTH
    (w, h), rects, cbar = panel_layout([(17.0, 19.7, False)] * 3 + [(17.0, 17.0, True)], colour_bar=True)
    centres = {round(r[1] + 0.5 * r[3], 6) for r in rects}  # panels are centred on their row
    assert len(centres) == 2 and w <= ROW_MAX_WIDTH + 1.3
    for r in rects:  # every panel inside the figure, at its box's aspect, none overlapping the colour bar
        assert 0 <= r[0] and r[0] + r[2] <= cbar[0] and 0 <= r[1] and r[1] + r[3] <= 1
    assert rects[0][2] * w / (rects[0][3] * h) == pytest.approx(17.0 / 19.7)


def test_grouped_lines_keep_every_segment_in_its_own_colour_and_go_far_to_near():
    import matplotlib

    from hairfield.io.render import _grouped_lines, _lut_keys

    rng = np.random.default_rng(3)
    seg = rng.normal(size=(500, 2, 2))
    depth = rng.uniform(-1.0, 2.0, 500)
    values = np.geomspace(1.0, 300.0, 500)[rng.permutation(500)]
    values[:3] = [0.1, 1e4, np.nan]  # under, over, not finite
    norm = matplotlib.colors.LogNorm(2.0, 200.0)
    cmap = matplotlib.colormaps["plasma"]
    keys = _lut_keys(values, norm, cmap.N)
    lines, member = _grouped_lines(seg, depth, keys, 8)
    # every segment once, as (start, end, NaN) rows, in its group's colour
    rows = np.concatenate(lines).reshape(-1, 3, 2)
    assert np.isnan(rows[:, 2]).all()
    got = sorted(map(tuple, rows[:, :2].reshape(-1, 4).round(12)))
    assert got == sorted(map(tuple, seg.reshape(-1, 4).round(12)))
    slab_of = np.minimum((8 * (depth - depth.min()) / np.ptp(depth)).astype(int), 7)
    colour = cmap(norm(values))
    seen_slab = -1
    for line, m in zip(lines, member, strict=True):
        segs = line.reshape(-1, 3, 2)[:, :2]
        idx = [int(np.flatnonzero((seg == s).all(axis=(1, 2)))[0]) for s in segs]
        assert len(set(slab_of[idx])) == 1 and slab_of[idx[0]] >= seen_slab  # far to near
        seen_slab = slab_of[idx[0]]
        assert np.allclose(colour[idx], colour[m], equal_nan=True)
    assert len(lines) <= 8 * (cmap.N + 3) and len(lines) < 500
