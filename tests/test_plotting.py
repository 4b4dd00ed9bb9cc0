"""Figures: what they draw, counted on the matplotlib objects."""

import numpy as np

from torchperiscope import plotting


def test_curves_break_and_are_marked_at_sections():
    """A refinement's soft widths are blocks of their own (each width's model scores on its own
    scale): one line segment per block, in one colour and one legend entry, a dotted line at each."""
    ys = np.r_[np.linspace(0, -30, 7), np.linspace(0, -18, 8)]
    fig = plotting.figure_curves({"-score": ys}, logy=False, sections=[(1, "0.5 px"), (8, "0.25 px")])
    ax = fig.axes[0]
    data = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]
    assert [ln.get_xdata().tolist() for ln in data] == [list(range(1, 8)), list(range(8, 16))]
    assert data[0].get_color() == data[1].get_color()
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["-score"]
    marks = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
    assert sorted(float(ln.get_xdata()[0]) for ln in marks) == [0.5, 7.5]
    assert [t.get_text() for t in ax.texts] == ["0.5 px", "0.25 px"]
    whole = plotting.figure_curves({"a": ys}).axes[0]  # no sections: one line, nothing marked
    assert len(whole.get_lines()) == 1 and not whole.texts
