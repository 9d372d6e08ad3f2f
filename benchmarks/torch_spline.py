"""The degree-1 spline kernel of torch-spline-conv in plain torch, for PyG without its
compiled kernel: used by tests/test_dgmc_reference.py and benchmarks/dgmc_reference.py
(the published DGMC's SplineConv calls `spline_basis` / `spline_weighting`)."""

import torch


def spline_basis(pseudo, kernel_size, is_open_spline, degree):
    """[E, D] pseudo in [0, 1] -> (basis [E, 2^D], weight_index [E, 2^D]).

    Per dimension d: v = u_d (k_d - 1) on an open spline, u_d k_d on a closed one; the
    corner s of the cell takes knot (floor(v) + s_d) mod k_d with weight 1 - frac(v)
    (s_d = 0) or frac(v) (s_d = 1), s_d the d-th bit of s; the basis is the product over
    d, the kernel index Σ_d i_d Π_{d' < d} k_{d'} (dimension 0 fastest).
    """
    assert degree == 1, "only degree-1 splines are re-implemented here"
    e, dims = pseudo.shape
    s = torch.arange(2**dims)
    basis = torch.ones(e, 2**dims, dtype=pseudo.dtype)
    index = torch.zeros(e, 2**dims, dtype=torch.long)
    offset = 1
    for d in range(dims):
        k = int(kernel_size[d])
        v = pseudo[:, d] * (k - int(is_open_spline[d]))
        lo = torch.floor(v)
        frac = (v - lo)[:, None]
        bit = ((s >> d) & 1)[None, :]
        index = index + ((lo.long()[:, None] + bit) % k) * offset
        basis = basis * torch.where(bit == 1, frac, 1.0 - frac)
        offset *= k
    return basis, index


def spline_weighting(x, weight, basis, weight_index):
    """out[e] = Σ_s basis[e, s] x[e] W[weight_index[e, s]], via a dense [E, K] basis."""
    k, c_in, c_out = weight.shape
    dense = basis.new_zeros(x.shape[0], k).scatter_add_(1, weight_index, basis)
    return (dense[:, :, None] * x[:, None, :]).reshape(x.shape[0], k * c_in) @ weight.reshape(
        k * c_in, c_out
    )
