"""Predictor presets."""

from __future__ import annotations

import pytest
import torch

from lapp_cli.predictor import apply_preset
from lapp_cli.spec.models import PreferenceSpec

torch.set_num_threads(1)

pytestmark = pytest.mark.unit


def test_presets() -> None:
    paper = apply_preset(PreferenceSpec(seq_len=8), "paper")
    assert (paper.layers, paper.embed_dim, paper.heads, paper.seq_len) == (6, 128, 8, 8)
    cpu = apply_preset(PreferenceSpec(), "cpu")
    assert cpu.layers * cpu.embed_dim < paper.layers * paper.embed_dim
    with pytest.raises(KeyError, match="cpu"):
        apply_preset(PreferenceSpec(), "huge")
