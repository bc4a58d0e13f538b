"""What the figures show: legends clear of the data, units in titles, the marked maximum, Fig. 7 in µm/µrad.

Each figure function is run with its saver replaced by one that keeps the matplotlib figure,
so the test inspects the artists (legend boxes, titles, markers) instead of pixels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import allocator
from allocator.analysis import orientation, sensitivity, workspace
from allocator.report import figures, figures_allocation
from allocator.report import sections

from .test_startup import SLIDE_TOML

MODELS = ["shoe_last", "vmc_3axis", "five_axis", "slide"]


@pytest.fixture
def kept(monkeypatch):
    """Figures drawn by the figure functions, not closed; closed at teardown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs: list = []

    def keep(fig, path, **_kw):
        fig.canvas.draw()
        figs.append(fig)
        return Path(path)

    monkeypatch.setattr(figures, "_save", keep)
    monkeypatch.setattr(figures_allocation, "save_figure", keep)
    yield figs
    for fig in figs:
        plt.close(fig)


def _machine(name: str, tmp_path: Path):
    if name == "slide":
        path = tmp_path / "slide.toml"
        path.write_text(SLIDE_TOML, encoding="utf-8")
        return allocator.load_model(path)
    return allocator.load_model(name)


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def _renderer(fig):
    if not hasattr(fig.canvas, "get_renderer"):  # pyplot's close() leaves a bare canvas behind
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
        fig.canvas.draw()
    return fig.canvas.get_renderer()


def _assert_legends_clear(fig) -> None:
    renderer = _renderer(fig)
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
    assert legends, "the figure has no legend"
    for leg in legends:
        box = leg.get_window_extent(renderer)
        for ax in fig.axes:
            assert not _overlaps(box, ax.get_window_extent(renderer)), "a legend covers an axes"


@pytest.mark.parametrize("name", MODELS)
def test_sweep_figures_keep_legends_off_the_curves_and_name_units(name: str, tmp_path: Path, kept) -> None:
    machine = _machine(name, tmp_path)
    st = machine.stations[0].name
    units = sections.units(machine)
    fixed = {v: machine.variables[v].lower for v in machine.variable_names}
    lengths = [v for v in machine.variable_names if machine.variables[v].kind == "length"]
    angles = [v for v in machine.variable_names if machine.variables[v].kind == "angle"]
    if len(lengths) >= 2:
        s1 = workspace.sweep(machine, st, lengths[0], fixed=fixed)
        s2 = workspace.sweep(machine, st, lengths[1], fixed=fixed)
        figures.fig4(s1, s2, tmp_path / "f4.png", units=units)
        fig = kept[-1]
        _assert_legends_clear(fig)
        for ax, sw in zip(fig.axes, (s1, s2)):
            title = ax.get_title()
            assert f"{sw.variable} ({sw.unit})" in title and "error (mm)" in title
            for other in sw.fixed:
                assert f"{other} = " in title and units[other] in title
    if angles:
        sw = workspace.sweep(machine, st, angles[0], fixed=fixed)
        i = int(np.argmax(sw.ev))
        figures.fig3(sw, tmp_path / "f3.png", units=units, peak=(float(sw.values[i]), float(sw.ev[i])))
        _assert_legends_clear(kept[-1])
        osw = orientation.orientation_sweep(machine, st, angles[0], fixed=fixed)
        figures.fig3b_orientation(osw, tmp_path / "f3b.png", units=units)
        _assert_legends_clear(kept[-1])
    if not lengths[1:] and not angles:
        sw = workspace.sweep(machine, st, machine.variable_names[0], fixed=fixed)
        plt = figures._pyplot()
        fig, ax = plt.subplots()
        figures._components(ax, sw, with_ev=True)
        fig.canvas.draw()
        kept.append(fig)
        _assert_legends_clear(fig)


@pytest.mark.parametrize("name", ["shoe_last", "vmc_3axis", "five_axis"])
def test_error_map_marks_the_given_peak_inside_the_axes(name: str, tmp_path: Path, kept) -> None:
    machine = _machine(name, tmp_path)
    st = machine.stations[0].name
    a, b = sections.map_variables(machine, st)[0]
    best = workspace.max_error_pose(machine, stations=[st])
    emap = workspace.error_map(machine, st, a, b, n=(9, 9), fixed=best.pose)
    figures.error_map_figure(emap, tmp_path / "map.png", units=sections.units(machine), peak=(best.pose, best.value))
    ax = kept[-1].axes[0]
    marks = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
    assert len(marks) == 1
    x, y = marks[0].get_xdata()[0], marks[0].get_ydata()[0]
    assert (x, y) == pytest.approx((best.pose[b], best.pose[a]))
    # A maximum on the edge of the range is drawn whole: inside the limits, not clipped.
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < x < x1 and y0 < y < y1
    assert not marks[0].get_clip_on()
    assert f"{best.value:.4f} mm" in ax.get_title()
    assert f"({emap.units[a]})" in ax.get_ylabel() and "mm" in ax.get_title()


def test_variance_labels_clear_of_the_other_panel_and_title_bounded(shoe_last, tmp_path: Path, kept) -> None:
    best = workspace.max_error_pose(shoe_last, stations=["1"])
    grades = {c: g for c, g in shoe_last.schemes["way2"].items()}
    grades["worm gear"] = 5
    contrib = sensitivity.variance_contributions(shoe_last, "1", best.pose, grades)
    # Without a label the figure names the grades themselves: the long title must wrap.
    figures.variance_figure(contrib, tmp_path / "v.png")
    fig = kept[-1]
    renderer = _renderer(fig)
    a, b = fig.axes[:2]
    frame = a.get_window_extent(renderer)
    for label in b.get_yticklabels():
        assert not _overlaps(label.get_window_extent(renderer), frame), label.get_text()
    title = fig._suptitle.get_text()
    assert "worm gear=5" in title
    assert max(len(line) for line in title.splitlines()) <= figures._TITLE_WIDTH
    assert fig._suptitle.get_window_extent(renderer).width <= fig.bbox.width
    figures.variance_figure(contrib, tmp_path / "v2.png", scheme=sections.scheme_label(shoe_last, grades))
    assert "scheme way2 with worm gear=5" in kept[-1]._suptitle.get_text().replace("\n", " ")


def test_parameter_histograms_in_micrometres_and_microradians(tmp_path: Path, kept) -> None:
    rng = np.random.default_rng(3)
    samples = {"o-a1.pos.ey": 2e-3 * rng.standard_normal(5000), "o-a1.pos.az": 4e-5 * rng.standard_normal(5000)}
    figures.histogram_parameters(samples, tmp_path / "h.png", title="x " * 200)
    fig = kept[-1]
    lin, ang = fig.axes[:2]
    assert lin.get_xlabel() == "value (µm)" and ang.get_xlabel() == "value (µrad)"
    # 2e-3 mm is 2 µm and 4e-5 rad is 40 µrad: the axes span a few σ in those units.
    assert 4 < lin.get_xlim()[1] < 20 and 80 < ang.get_xlim()[1] < 400
    for ax in (lin, ang):
        assert ax.xaxis.get_offset_text().get_text() == ""  # no "1e-4" multiplier
    assert max(len(line) for line in fig._suptitle.get_text().splitlines()) <= figures._TITLE_WIDTH


def test_pareto_figure_has_target_line_optimum_and_outside_legend(shoe_last, tmp_path: Path, kept) -> None:
    from allocator.allocation import design, pareto_front

    best = design.allocate(shoe_last, target=0.667, radius=0.05, mc_samples=0, with_relaxation=False)
    problem = design.build_problem(shoe_last, best.constraints, target=0.667, radius=0.05)
    front = pareto_front(problem, [0.6, 0.667, 0.7])
    schemes = {"way2": {"cost": design.scheme_cost(shoe_last, shoe_last.schemes["way2"]), "probability": 0.72}}
    figures_allocation.pareto_figure(front, schemes, tmp_path / "p.png", radius=0.05, target=0.667,
                                     optimum=(best.probability, best.cost))
    fig = kept[-1]
    ax = fig.axes[0]
    vertical = [ln for ln in ax.get_lines() if len(set(ln.get_xdata())) == 1 and ln.get_xdata()[0] == 0.667]
    assert vertical, "no target line"
    stars = [ln for ln in ax.get_lines() if ln.get_marker() == "*"]
    assert len(stars) == 1 and stars[0].get_xdata()[0] == best.probability and stars[0].get_ydata()[0] == best.cost
    _assert_legends_clear(fig)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("target" in t for t in texts) and any(f"{best.cost:.1f}" in t for t in texts)
