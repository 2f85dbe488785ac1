"""The world features' cell attention equals nn.TransformerDecoder over the materialised memory tokens."""

from __future__ import annotations

import pytest
import torch

from dynflowdrive.config import VaeConfig, WorldModelConfig
from dynflowdrive.model.cell_attention import attend_cells
from dynflowdrive.model.world_features import build_world_features

TINY_VAE = VaeConfig(block_out_channels=(8, 16), norm_num_groups=8, latent_channels=4)


def close(a: torch.Tensor, b: torch.Tensor, tolerance: float = 2e-5) -> bool:
    """Equal to float32 rounding: every entry within ``tolerance`` times the reference b's largest magnitude (>= 1)."""
    return a.shape == b.shape and bool((a - b).abs().max() <= tolerance * b.abs().max().clamp(min=1.0))


def features(layers: int, width: int = 32, heads: int = 4):
    config = WorldModelConfig(kind="flow", heads=heads, feedforward=64, latent_pool=1, feature_layers=layers)
    module = build_world_features(config, TINY_VAE, width, seed=3)
    with torch.no_grad():  # non-zero biases and embeddings, so that every offset term is exercised
        generator = torch.Generator().manual_seed(1)
        for parameter in module.parameters():
            if parameter.requires_grad:
                parameter.add_(0.3 * torch.randn(parameter.shape, generator=generator))
    return module


@pytest.mark.parametrize("layers", [1, 2])
def test_forward_and_gradients_equal_the_decoder_over_the_memory_tokens(layers):
    module = features(layers)
    generator = torch.Generator().manual_seed(0)
    latents = torch.randn(3, 2, 4, 5, 7, generator=generator)  # (B, V, C, h, w)
    queries = torch.randn(3, 6, 32, generator=generator, requires_grad=True)
    weights = torch.randn(3, 6, 32, generator=generator)

    fused = module.attend(queries, latents)
    reference = module.attention(queries, module.tokens(latents))
    assert fused.shape == (3, 6, 32)
    assert close(fused, reference)

    trainable = [p for p in module.parameters() if p.requires_grad] + [queries]
    fused_grads = torch.autograd.grad((fused * weights).sum(), trainable, allow_unused=True)
    reference_grads = torch.autograd.grad((reference * weights).sum(), trainable, allow_unused=True)
    names = [n for n, p in module.named_parameters() if p.requires_grad] + ["queries"]
    for name, fast, slow in zip(names, fused_grads, reference_grads, strict=True):
        assert slow is not None, name
        fast = torch.zeros_like(slow) if fast is None else fast
        if name.endswith("multihead_attn.in_proj_bias"):  # b_k cannot move a softmax: zero in both, to rounding
            assert max(slow[32:64].abs().max(), fast[32:64].abs().max()) < 1e-4 * slow.abs().max()
        assert close(fast, slow, 1e-4), name


def test_the_module_forward_takes_the_cell_attention_path():
    module = features(1)
    generator = torch.Generator().manual_seed(2)
    images = torch.randint(0, 256, (2, 2, 3, 16, 24), generator=generator, dtype=torch.uint8)
    queries = torch.randn(2, 5, 32, generator=generator)
    reference = module.attention(queries, module.tokens(module.latents(images)))
    assert close(module(images, queries), reference)
    calls = []
    original = module.attention.layers[0].multihead_attn.forward
    module.attention.layers[0].multihead_attn.forward = lambda *a, **k: calls.append(1) or original(*a, **k)
    module(images, queries)
    assert calls == []  # the memory tokens' keys and values are never formed


def test_a_cell_count_that_is_not_views_by_cells_is_refused():
    module = features(1)
    layer = module.attention.layers[0]
    with pytest.raises(ValueError, match=r"V\*h\*w = 2\*35 cells, got 69"):
        attend_cells(layer.multihead_attn, torch.zeros(1, 3, 32), torch.zeros(1, 69, 32), module.latent_mlp[2],
                     torch.zeros(2, 32), torch.zeros(35, 32))


def test_another_width_head_count_and_grid_give_the_same_attention():
    module = features(1, width=48, heads=2)
    latents = torch.randn(2, 3, 4, 2, 3, generator=torch.Generator().manual_seed(4))
    queries = torch.randn(2, 4, 48, generator=torch.Generator().manual_seed(5))
    hidden, view, position = module.cells(latents)
    layer = module.attention.layers[0]
    y = layer.norm2(queries)
    fused = attend_cells(layer.multihead_attn, y, hidden, module.latent_mlp[2], view, position)
    memory = module.tokens(latents)
    reference = layer.multihead_attn(y, memory, memory, need_weights=False)[0]
    assert close(fused, reference)
