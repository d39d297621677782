"""Atomic writes give files and folders the permissions of ordinary ones (umask), not mkstemp's 0600/0700."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from mgwarp import Skin
from mgwarp.fileio import atomic_write, current_umask, make_temp_dir, write_stream_atomic, write_text_atomic
from mgwarp.model import ModelConfig, build_model
from mgwarp.train import save_checkpoint


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_current_umask_reads_without_changing_it(umask_022):
    assert current_umask() == 0o022
    assert os.umask(0o022) == 0o022  # still set


def test_atomic_writes_follow_the_umask(tmp_path, umask_022, robot):
    write_text_atomic(tmp_path / "a.txt", "x")
    atomic_write(tmp_path / "b.bin", lambda tmp: tmp.write_bytes(b"y"))
    write_stream_atomic(tmp_path / "c.json", lambda f: f.write(b"{}"))
    Skin.sample(robot, spacing=0.08).save(tmp_path / "skin.npz")
    for name in ("a.txt", "b.bin", "c.json", "skin.npz"):
        assert _mode(tmp_path / name) == 0o644, name
    assert _mode(make_temp_dir(tmp_path, prefix=".x.")) == 0o755
    os.umask(0o027)
    write_text_atomic(tmp_path / "d.txt", "x")
    assert _mode(tmp_path / "d.txt") == 0o640


def test_checkpoint_folders_follow_the_umask(tmp_path, umask_022):
    model = build_model(ModelConfig(n_points=4, n_dof=2, width=8, depth=1, encoder_hidden=0))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    final = save_checkpoint(tmp_path, model, optimizer, scheduler, torch.Generator(), {"epoch": 1}, keep=2)
    assert _mode(final) == 0o755
    assert all(_mode(f) == 0o644 for f in final.iterdir())
