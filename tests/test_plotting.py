"""curves.png: a logged value with its standard error beside it is drawn with a band."""

import math

import pytest

import sbrl.plotting as plotting


def test_a_value_logged_with_its_standard_error_gets_a_band(monkeypatch, tmp_path):
    figures = []
    monkeypatch.setattr(plotting, "save_figure", lambda fig, path: figures.append(fig) or path)
    history = {"model/heldout_nll": [math.nan, -30.0, -35.0], "model/heldout_nll_stderr": [math.nan, 0.3, 0.1],
               "model/nll": [-40.0, -41.0, -42.0]}
    plotting.plot_curves(history, ("model/heldout_nll", "model/nll"), tmp_path / "curves.png")
    banded, plain = figures[0].axes
    assert banded.get_title() == "model/heldout_nll" and len(banded.collections) == 1
    low, high = banded.collections[0].get_paths()[0].vertices[:, 1].min(), banded.collections[0].get_paths()[0].vertices[:, 1].max()
    assert (low, high) == pytest.approx((-35.2, -29.4))      # two standard errors either side: -35 - 0.2, -30 + 0.6
    assert plain.get_title() == "model/nll" and not plain.collections
