"""Cross-attention of a few queries to thousands of VAE cells, without materialising the cells' keys and values.

The paper's world feature extractor (eq. 5) reads every cell j of every view through a light MLP and
cross-attends the scene queries to the result:

    m_j = W_2 g_j + b_2 + e_view(j) + p_cell(j),  g_j = GELU(W_1 c_j + b_1)       (the cell's memory token)
    k_j = W_k m_j + b_k,  v_j = W_v m_j + b_v,  out_i = W_o [softmax_j(q_i . k_j / sqrt(d)) v_j]_heads + b_o

With N cells (2,688 at the default) and Ns queries (16), computing m, k and v costs 3 N D^2 per sample and
frame, most of the extractor. The same numbers follow from the MLP's hidden activations g alone, because the
maps are linear and a softmax ignores what every logit shares:

    q_i^h . k_j^h = (W_k^h W_2)^T q_i^h . g_j + q_i^h . W_k^h (b_2 + e_view(j) + p_cell(j)) + q_i^h . b_k^h
    sum_j a_ij^h v_j^h = W_v^h W_2 (sum_j a_ij^h g_j) + sum_j a_ij^h W_v^h (b_2 + e_view(j) + p_cell(j)) + b_v^h

(the last key term is the same for every j; sum_j a_ij = 1). The per-cell offsets do not depend on the
sample: they are projected once per call, from V + h*w embeddings instead of N tokens. What remains per sample
is 4 H Ns N (Dh + d) multiply-adds instead of 3 N D^2 + 2 Ns N D: 2.6x fewer at the default sizes. The
result equals ``nn.MultiheadAttention(query, m, m)`` to rounding (``tests/test_cell_attention.py``).

Dimensions: B batch, Nq queries, N = V*h*w cells (view-major), D width, Dh the MLP's hidden width, H heads,
d = D / H.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def cell_offsets(weight: Tensor, view: Tensor, position: Tensor, bias: Tensor | None = None) -> Tensor:
    """W (b_2 + e_view + p_cell) + bias for every cell, projected from the V + h*w embeddings.

    Args:
        weight: (D, D) a projection (W_k or W_v).
        view: (V, D) view embeddings, b_2 already added.
        position: (h*w, D) cell embeddings.
        bias: (D,) added once per cell after the projection (b_v), or None (the keys).
    Returns:
        (N, D), view-major.
    """
    return (F.linear(view, weight, bias)[:, None] + (position @ weight.T)[None]).flatten(0, 1)


def attend_cells(attention: nn.MultiheadAttention, query: Tensor, hidden: Tensor, output: nn.Linear,
                 view: Tensor, position: Tensor) -> Tensor:
    """``attention(query, m, m)`` with m_j = output(hidden_j) + view(j) + position(j), without forming m.

    Args:
        attention: batch-first multi-head attention with a packed in-projection and no dropout.
        query: (B, Nq, D) the (normalised) queries.
        hidden: (B, N, Dh) the MLP's hidden activations g, view-major then row-major.
        output: the MLP's last layer, Dh -> D.
        view: (V, D) one embedding per view.
        position: (h*w, D) one embedding per cell of a view.
    Returns:
        (B, Nq, D), as the attention module's first output.
    """
    batch, queries, width = query.shape
    cells, heads = hidden.shape[1], attention.num_heads
    if cells != view.shape[0] * position.shape[0]:
        raise ValueError(f"hidden must hold V*h*w = {view.shape[0]}*{position.shape[0]} cells, got {cells}")
    head_width = width // heads
    w_q, w_k, w_v = attention.in_proj_weight.chunk(3)  # (D, D) each
    b_q, _, b_v = attention.in_proj_bias.chunk(3)  # b_k adds the same logit to every cell: the softmax drops it
    view = view + output.bias  # (V, D): b_2 belongs to every cell's memory
    key_map = w_k.view(heads, head_width, width) @ output.weight  # (H, d, Dh) = W_k^h W_2
    value_map = w_v.view(heads, head_width, width) @ output.weight  # (H, d, Dh) = W_v^h W_2
    key_offset = cell_offsets(w_k, view, position).view(cells, heads, head_width)
    value_offset = cell_offsets(w_v, view, position, b_v).view(cells, heads, head_width)  # (N, H, d)

    q = F.linear(query, w_q, b_q).view(batch, queries, heads, head_width).transpose(1, 2)  # (B, H, Nq, d)
    hidden_query = (q @ key_map).reshape(batch, heads * queries, -1)  # (B, H*Nq, Dh)
    logits = (hidden_query @ hidden.transpose(1, 2)).view(batch, heads, queries, cells)  # (B, H, Nq, N)
    logits = logits + torch.einsum("bhqd,nhd->bhqn", q, key_offset)
    weights = torch.softmax(logits * head_width ** -0.5, dim=-1)  # (B, H, Nq, N)
    pooled = (weights.view(batch, heads * queries, cells) @ hidden).view(batch, heads, queries, -1)  # (B, H, Nq, Dh)
    values = torch.einsum("bhqe,hde->bhqd", pooled, value_map) + torch.einsum("bhqn,nhd->bhqd", weights, value_offset)
    return attention.out_proj(values.transpose(1, 2).reshape(batch, queries, width))
