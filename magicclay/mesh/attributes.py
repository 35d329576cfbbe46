"""Attribute tables through topology changes, and skin-weight re-sparsification.

A table is a dict of named columns sharing a leading dimension (V for vertex tables, F for
face tables). Floating columns interpolate; integer and bool columns are identities, so a
new row gets -1 (False) instead of a blend of unrelated ids.
"""

from __future__ import annotations

import torch

NEW_INTEGER_ROW = -1
NEW_BOOL_ROW = False

AttributeTable = dict[str, torch.Tensor]


def select_rows(table: AttributeTable, index: torch.Tensor) -> AttributeTable:
    """Every column gathered at `index` ((N,) int64 row ids, or (R,) bool keep mask)."""
    return {name: column[index] for name, column in table.items()}


def concat_rows(table: AttributeTable, extra: AttributeTable) -> AttributeTable:
    """Every column with the rows of `extra` (same names, same trailing shapes) appended."""
    return {name: torch.cat((column, extra[name])) for name, column in table.items()}


def blend_rows(table: AttributeTable, parents: torch.Tensor, weights: torch.Tensor) -> AttributeTable:
    """Rows for N new elements made from P parents each.

    parents: (N, P) int64 row ids; weights: (N, P) float, rows summing to 1.
    Floating columns get the weighted sum of their parents' rows; integer columns -1,
    bool columns False (identities such as `source_index` must never be averaged).
    """
    rows = {}
    for name, column in table.items():
        shape = (parents.shape[0], *column.shape[1:])
        if column.dtype == torch.bool:
            rows[name] = torch.full(shape, NEW_BOOL_ROW, dtype=torch.bool, device=column.device)
        elif column.dtype.is_floating_point or column.dtype.is_complex:
            w = weights.to(column.dtype).reshape(*parents.shape, *([1] * (column.dim() - 1)))
            rows[name] = (column[parents] * w).sum(dim=1)
        else:
            rows[name] = torch.full(shape, NEW_INTEGER_ROW, dtype=column.dtype, device=column.device)
    return rows


def resparsify_weights(dense: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the k largest influences per vertex and renormalise them to sum to 1.

    dense: (V, J) float non-negative weights (e.g. blended skin weights after ROAR).
    Returns indices (V, k) int64 and weights (V, k) of dense's dtype, sorted by decreasing
    weight. When J < k, or a vertex has fewer than k positive weights, the remaining slots are
    padded with index 0 and weight 0. A row with no positive weight gets all-zero weights.
    """
    if k <= 0:
        raise ValueError(f"k must be positive, got {k}")
    num_vertices, num_joints = dense.shape
    kept = min(k, num_joints)
    weights, indices = torch.topk(dense.clamp(min=0), kept, dim=1)
    positive = weights > 0
    weights = torch.where(positive, weights, torch.zeros_like(weights))
    indices = torch.where(positive, indices, torch.zeros_like(indices))
    total = weights.sum(dim=1, keepdim=True)
    weights = torch.where(total > 0, weights / torch.where(total > 0, total, torch.ones_like(total)), weights)
    pad = k - kept
    if pad:
        weights = torch.cat((weights, weights.new_zeros(num_vertices, pad)), dim=1)
        indices = torch.cat((indices, indices.new_zeros(num_vertices, pad)), dim=1)
    return indices, weights
