"""The head fine-tune's decode (training/head_finetune.py): batch by batch into one tensor, the same numbers."""

from __future__ import annotations

import pytest
import torch
from tiny_tpsdrive import tiny_config

from tpsdrive.tokenizer.model import AgentCentricTokenizer
from tpsdrive.training.head_finetune import decode_all


@pytest.fixture(scope="module")
def tokenizer():
    torch.manual_seed(0)
    return AgentCentricTokenizer(tiny_config().tokenizer).set_phase("residual").eval()


def test_decode_all_of_maps_equals_the_stacked_tensor_and_the_concatenated_chunks(tokenizer):
    c = tokenizer.config.in_channels
    maps = [torch.rand(c, 32, 32, generator=torch.Generator().manual_seed(i)) for i in range(7)]
    stacked = torch.stack(maps)
    for levels in (1, 3):
        with torch.no_grad():  # what decode_all did before: every chunk held, then concatenated
            reference = torch.cat([tokenizer.decode(tokenizer.encode(stacked[i:i + 3], levels=levels), levels=levels)
                                   for i in range(0, 7, 3)])
        from_maps = decode_all(tokenizer, maps, levels, batch=3)  # a ragged last batch (7 = 3 + 3 + 1)
        assert from_maps.shape == (7, c, 32, 32)
        assert torch.equal(from_maps, reference)
        assert torch.equal(decode_all(tokenizer, stacked, levels, batch=3), reference)
    # the levels matter (a decode that ignored them would pass the equalities above)
    assert not torch.equal(decode_all(tokenizer, maps, 1, batch=3), decode_all(tokenizer, maps, 3, batch=3))


def test_decode_all_refuses_no_maps(tokenizer):
    with pytest.raises(ValueError, match="no BEV maps"):
        decode_all(tokenizer, [], 1)
