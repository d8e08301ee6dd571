"""`esd plot`: the paper's figure from the committed reference bags."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from conftest import REPO_ROOT
import numpy as np
import pytest

from esd_ros.analysis.plots import (
    DIP_HALF_WINDOW_S,
    MARGIN_LEGEND,
    BarrierLook,
    PlotError,
    barrier_looks,
    build_dip_figure,
    build_figure,
    expected_axes_count,
    read_series,
    shape_drawing,
)
from esd_ros.cli import main as esd_main
from esd_ros.contract.units import MM_PER_M
from esd_ros.core.barriers import (
    BarrierKind,
    BarrierTypeError,
    LatchRule,
    Sphere,
    SphereBarrier,
    TumorMarginBarrier,
)

REFERENCE = REPO_ROOT / 'bags' / 'reference'
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def scenario4_run():  # noqa: ANN201 - a RunSeries
    """Read the scenario 4 reference bag (three constraints, depth shell) once."""
    return read_series(REFERENCE / 'scenario4')


def test_plot_command_writes_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 0 and a nonzero PNG at -o."""
    output = tmp_path / 'figures' / 'scenario4.png'
    assert esd_main(['plot', str(REFERENCE / 'scenario4'), '-o', str(output)]) == 0
    data = output.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    assert str(output) in capsys.readouterr().out


def test_figure_has_the_papers_panels(scenario4_run) -> None:  # noqa: ANN001
    """Top view, 3-D view, one h panel per constraint, three velocity components; mm units."""
    figure = build_figure([scenario4_run])
    axes = figure.get_axes()
    assert scenario4_run.labels == ('tumor/target', 'tumor/preserved', 'depth/target')
    assert len(axes) == expected_axes_count([scenario4_run]) == 2 + 3 + 3
    assert [ax.name for ax in axes].count('3d') == 1
    top = axes[0]
    assert (top.get_xlabel(), top.get_ylabel()) == ('x (mm)', 'y (mm)')
    legend = [text.get_text() for text in top.get_legend().get_texts()]
    assert 'safe marking point' in legend and 'unsafe marking point' in legend
    assert any(text.startswith('depth shell R = 4.5 mm') for text in legend)
    h_axes = axes[2:5]
    assert all(ax.get_ylabel() == 'h (mm)' for ax in h_axes)
    assert 'depth/target' in h_axes[2].get_title()
    velocity_axes = axes[5:]
    assert all('(mm/s)' in ax.get_ylabel() for ax in velocity_axes)
    assert velocity_axes[-1].get_xlabel() == 'time (s)'
    # h drawn is h of the recorded tip: its minimum is the verifier's
    assert scenario4_run.report.safe
    assert scenario4_run.barrier.shape == (scenario4_run.report.samples, 3)


def test_barriers_are_drawn_from_their_shapes(scenario4_run) -> None:  # noqa: ANN001
    """Margins as dashed circles named after their tumors, the shell a ring around its margin."""
    looks = barrier_looks(scenario4_run.scenario)
    assert [barrier.label for barrier, _ in looks] == list(scenario4_run.labels)
    assert [look.legend for _, look in looks] == [MARGIN_LEGEND, None, 'depth shell R = 4.5 mm']
    assert [look.caption for _, look in looks] == [
        'target (remove)\nr = 3 mm', 'preserved (preserve)\nr = 2.5 mm', None]
    target, _, shell = (barrier for barrier, _ in looks)
    assert looks[2][1].hole == target.shape and shell.shape.center == target.shape.center
    top = build_figure([scenario4_run]).get_axes()[0]
    ring = next(patch for patch in top.patches if type(patch).__name__ == 'Wedge')
    assert (ring.r, ring.width) == pytest.approx((4.5, 1.5))
    circles = [patch for patch in top.patches if type(patch).__name__ == 'Circle']
    assert sorted(circle.radius for circle in circles) == pytest.approx([2.5, 3.0])
    assert {text.get_text() for text in top.texts} >= {'target (remove)\nr = 3 mm'}


def test_any_sphere_barrier_is_drawn_and_an_unknown_shape_is_named() -> None:
    """A keep-in sphere around nothing is a full disc; a shape with no drawing is refused."""
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    region = SphereBarrier('region', (0.0, 0.0, 0.0), 0.01, BarrierKind.KEEP_IN, LatchRule.ALWAYS)
    shape_drawing(region).top(ax, region.shape, BarrierLook(region.kind, legend='region'))
    (disc,) = ax.patches
    assert disc.width is None and disc.r == pytest.approx(10.0)
    assert shape_drawing(TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.001)).size(
        Sphere((0.0, 0.0, 0.0), 0.001)) == '1 mm'

    @dataclass(frozen=True)
    class Plane:
        normal: tuple[float, float, float]

    @dataclass(frozen=True)
    class Wall(SphereBarrier):
        @property
        def shape(self) -> Plane:  # type: ignore[override] - a shape plots has no drawing for
            return Plane((0.0, 0.0, 1.0))

    wall = Wall('wall', (0.0, 0.0, 0.0), 0.01, BarrierKind.KEEP_OUT, LatchRule.ALWAYS)
    with pytest.raises(BarrierTypeError, match="'wall': no drawing for shape Plane"):
        shape_drawing(wall)


def test_dip_figure_projects_on_the_barriers_gradient(scenario4_run) -> None:  # noqa: ANN001
    """Around scenario 4's minimum (the depth shell) the safe velocity is projected inwards."""
    figure = build_dip_figure([scenario4_run])
    normal = figure.get_axes()[1]
    safe_line = next(line for line in normal.get_lines() if 'safe' in line.get_label())
    column = scenario4_run.labels.index('depth/target')
    values = np.where(scenario4_run.enforced, scenario4_run.barrier, np.inf)
    index = int(np.argmin(values[:, column]))
    assert int(np.argmin(values.min(axis=1))) == index   # the shell holds the run's minimum
    center = np.asarray(scenario4_run.scenario.tumor('target').center)
    tip_at = {int(t): i for i, t in enumerate(scenario4_run.pose_stamps_ns)}
    safe = scenario4_run.safe
    times = scenario4_run.seconds(safe) - scenario4_run.tip_times[index]
    near = [k for k, t in enumerate(safe.stamps_ns)
            if int(t) in tip_at and abs(times[k]) <= DIP_HALF_WINDOW_S]
    offsets = scenario4_run.tip.values[[tip_at[int(safe.stamps_ns[k])] for k in near]] - center
    inward = -offsets / np.linalg.norm(offsets, axis=1, keepdims=True)
    expected = np.sum(inward * safe.values[near], axis=1) * MM_PER_M
    # a dot of a unit vector (np.linalg.norm, BLAS) with O(1) mm/s velocities may cancel to ~0:
    # 16 ulps of the O(1) terms absolute, not ulps of the result
    np.testing.assert_allclose(safe_line.get_ydata(), expected, rtol=1e-12,
                               atol=16 * np.finfo(float).eps)


def test_overlay_draws_one_path_per_bag(scenario4_run) -> None:  # noqa: ANN001
    """Two runs of one scenario overlay: a tip-path legend entry each."""
    figure = build_figure([scenario4_run, scenario4_run])
    legend = [text.get_text() for text in figure.get_axes()[0].get_legend().get_texts()]
    assert sum(text.startswith('alpha = 1.5 1/s') for text in legend) == 2


def test_overlay_of_different_scenarios_is_refused(scenario4_run) -> None:  # noqa: ANN001
    """Bags of different geometry cannot share the drawing of one scene."""
    with pytest.raises(PlotError, match='different geometry'):
        build_figure([scenario4_run, read_series(REFERENCE / 'scenario1')])


def test_plot_of_a_missing_bag_exits_2(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 naming the bag, and no figure."""
    output = tmp_path / 'x.png'
    assert esd_main(['plot', str(tmp_path / 'nothing'), '-o', str(output)]) == 2
    assert 'nothing' in capsys.readouterr().err
    assert not output.exists()


def _bad_bags(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Make each kind of bag a figure cannot honestly be drawn from: (path, what stderr says)."""
    import shutil

    import numpy as np
    from test_bag_reader import cut_bag, pose_topic, write_topics
    from test_verify import write_bag

    from esd_ros.core.scenario import load_scenario

    scenario = load_scenario('scenario1').to_yaml()
    nan = write_bag(tmp_path / 'nan', np.full((50, 3), np.nan), scenario)
    truncated = tmp_path / 'truncated'
    shutil.copytree(REFERENCE / 'scenario1', truncated)
    cut_bag(truncated, 0.3)
    no_pose = write_bag(tmp_path / 'no-pose', np.zeros((0, 3)), scenario)
    (tmp_path / 'empty.mcap').write_bytes(b'')
    (tmp_path / 'garbage.mcap').write_bytes(bytes(range(256)) * 4)
    no_scenario = write_topics(tmp_path / 'no-scenario', {'/ee_pose': pose_topic(10)})
    return {
        'nan': (nan, '50 of 50 /ee_pose samples have non-finite (NaN or inf) positions'),
        'truncated': (truncated, 'truncated (no metadata.yaml'),
        'no-pose': (no_pose, 'no /ee_pose message'),
        'empty': (tmp_path / 'empty.mcap', 'empty file (0 bytes)'),
        'garbage': (tmp_path / 'garbage.mcap', 'not an MCAP file (bad magic'),
        'no-scenario': (no_scenario, 'no /scenario message'),
    }


def test_bags_that_cannot_be_drawn_give_one_line_and_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """NaN tips, a truncated bag, no /ee_pose, an empty or garbage file: one line, exit 2."""
    for name, (bag, says) in _bad_bags(tmp_path).items():
        output = tmp_path / f'{name}.png'
        capsys.readouterr()
        assert esd_main(['plot', str(bag), '-o', str(output)]) == 2, name
        captured = capsys.readouterr()
        lines = captured.err.splitlines()
        assert len(lines) == 1 and lines[0].startswith('esd: error: '), (name, captured.err)
        assert says in lines[0] and str(bag) in lines[0], (name, lines[0])
        assert 'Traceback' not in captured.err + captured.out
        assert not output.exists()
