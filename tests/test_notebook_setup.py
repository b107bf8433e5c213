"""vdepth.notebook.setup: the budget switch, the data folders from the environment, seeds, figure defaults."""
from __future__ import annotations

import matplotlib
import numpy as np
import pytest
import torch

matplotlib.use("Agg")

from vdepth.notebook import MIN_FONT_PT, setup  # noqa: E402


def test_setup_reads_the_environment(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tmp_path))
    monkeypatch.delenv("VDEPTH_SPLITS_DIR", raising=False)
    monkeypatch.delenv("VDEPTH_MAKE3D_DIR", raising=False)
    monkeypatch.setenv("CI", "true")
    nb = setup(seed=3)
    assert nb.fast and nb.kitti_root == tmp_path.resolve() and nb.splits_dir is None and nb.make3d_dir is None
    assert nb.scratch.is_dir() and (nb.repo / "vdepth" / "notebook.py").is_file()
    assert "short (CI) budget" in capsys.readouterr().out
    monkeypatch.delenv("CI")
    monkeypatch.delenv("VDEPTH_FAST", raising=False)
    assert not setup(need_kitti=False).fast


def test_setup_names_a_missing_data_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    with pytest.raises(RuntimeError, match="VDEPTH_KITTI_ROOT is not set"):
        setup()
    assert setup(need_kitti=False).kitti_root is None
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(tmp_path / "nowhere"))
    with pytest.raises(RuntimeError, match="nowhere.*not a folder"):
        setup()


def test_setup_seeds_and_figure_defaults(monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.delenv("VDEPTH_KITTI_ROOT", raising=False)
    setup(seed=7, need_kitti=False)
    a = (np.random.rand(3), torch.rand(3))
    setup(seed=7, need_kitti=False, grad=False)
    b = (np.random.rand(3), torch.rand(3))
    assert np.array_equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.is_grad_enabled()
    torch.set_grad_enabled(True)
    assert plt.rcParams["font.size"] >= MIN_FONT_PT and plt.rcParams["xtick.labelsize"] >= MIN_FONT_PT


def test_without_paths_writes_the_data_folders_as_their_variables(tmp_path, monkeypatch, capsys):
    kitti, splits = tmp_path / "kitti", tmp_path / "splits"
    kitti.mkdir()
    splits.mkdir()
    monkeypatch.setenv("VDEPTH_KITTI_ROOT", str(kitti))
    monkeypatch.setenv("VDEPTH_SPLITS_DIR", str(splits))
    monkeypatch.delenv("VDEPTH_MAKE3D_DIR", raising=False)
    nb = setup()
    text = f"SnippetDataset({kitti}): snippets=4; lists in {splits}/eigen; config {nb.repo}/configs/a.toml"
    assert nb.without_paths(text) == ("SnippetDataset($VDEPTH_KITTI_ROOT): snippets=4; lists in "
                                      "$VDEPTH_SPLITS_DIR/eigen; config configs/a.toml")
    assert str(tmp_path) not in nb.without_paths(text)
