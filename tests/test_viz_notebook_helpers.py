"""vdepth.viz.show_map (a map with a labelled colour bar) and redraw_on_change (sliders for notebooks)."""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from vdepth.viz import redraw_on_change, show_map


def test_show_map_labels_its_colour_bar_and_greys_invalid_pixels():
    fig = Figure()
    ax = fig.add_subplot()
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    valid = values > 2
    shown = show_map(ax, values, "depth [m]", "viridis", 0, 10, valid=valid, title="t")
    colorbars = [a for a in fig.axes if a is not ax]
    assert len(colorbars) == 1 and colorbars[0].get_ylabel() == "depth [m]"
    data = shown.get_array()
    assert np.isnan(np.ma.getdata(data)[~valid]).all() and np.ma.getdata(data)[valid].tolist() == values[valid].tolist()
    assert shown.get_clim() == (0, 10) and ax.get_title() == "t"


def test_redraw_on_change_draws_only_when_a_slider_moves():
    widgets = pytest.importorskip("ipywidgets")
    calls = []
    a, b = widgets.FloatSlider(value=1.0), widgets.IntSlider(value=2)
    box = redraw_on_change(lambda a, b: calls.append((a, b)), a=a, b=b)
    assert calls == [] and list(box.children[:2]) == [a, b]
    a.value = 3.0
    b.value = 5
    assert calls == [(3.0, 2), (3.0, 5)]
