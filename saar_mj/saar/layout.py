"""The packed layout the compiled kernel shares with its Python side: every parameter of the
closed loop travels in one flat float array, in the order of ``PARAM_ORDER``, with shapes derived
from (N, n, m, M); ``P_*`` are the positions in that order (compile-time constants of the kernel).
"""

from __future__ import annotations

import numpy as np

# name -> shape as a function of (N, n, m, M)
PARAM_ORDER = (
    ("S", lambda N, n, m, M: (n, n)),
    ("lam_re", lambda N, n, m, M: (n,)), ("lam_im", lambda N, n, m, M: (n,)),
    ("V_re", lambda N, n, m, M: (n, n)), ("V_im", lambda N, n, m, M: (n, n)),
    ("c_re", lambda N, n, m, M: (n, M)), ("c_im", lambda N, n, m, M: (n, M)),
    ("A", lambda N, n, m, M: (N, n, n)), ("B", lambda N, n, m, M: (N, n, m)),
    ("K", lambda N, n, m, M: (N, m, n)), ("H", lambda N, n, m, M: (N, m, n)),
    ("BtP", lambda N, n, m, M: (N, m, n)),
    ("q", lambda N, n, m, M: (N,)), ("alpha", lambda N, n, m, M: (N,)), ("c", lambda N, n, m, M: (N,)),
    ("delta", lambda N, n, m, M: (N, N)),
    ("a_kind", lambda N, n, m, M: (N,)), ("a_amp", lambda N, n, m, M: (N, m)), ("a_rate", lambda N, n, m, M: (N, m)),
    ("a_omega", lambda N, n, m, M: (N, m)), ("a_phase", lambda N, n, m, M: (N, m)),
    ("a_start", lambda N, n, m, M: (N,)), ("a_offset", lambda N, n, m, M: (N,)),
    ("ol_kind", lambda N, n, m, M: (N,)), ("ol_amp", lambda N, n, m, M: (N, n)),
    ("ol_rate", lambda N, n, m, M: (N, n)), ("ol_omega", lambda N, n, m, M: (N, n)),
    ("ol_phase", lambda N, n, m, M: (N, n)), ("ol_start", lambda N, n, m, M: (N,)),
    ("ol_offset", lambda N, n, m, M: (N,)),
    # scalars: layer_floor, c0, resilient, compensation, cbf, d_s, input bound (inf: none), joint scheme
    ("scalars", lambda N, n, m, M: (8,)),
)
# positions in PARAM_ORDER (compile-time constants of the kernel)
(P_S, P_LAM_RE, P_LAM_IM, P_V_RE, P_V_IM, P_C_RE, P_C_IM, P_A, P_B, P_K, P_H, P_BTP, P_Q, P_ALPHA, P_C, P_DELTA,
 P_A_KIND, P_A_AMP, P_A_RATE, P_A_OMEGA, P_A_PHASE, P_A_START, P_A_OFFSET, P_OL_KIND, P_OL_AMP, P_OL_RATE,
 P_OL_OMEGA, P_OL_PHASE, P_OL_START, P_OL_OFFSET, P_SCALARS) = range(len(PARAM_ORDER))
assert len(PARAM_ORDER) == P_SCALARS + 1 and PARAM_ORDER[P_OL_OFFSET][0] == "ol_offset"


def param_offsets(dims) -> np.ndarray:
    """Start of every parameter in the flat array, and its end as the last entry."""
    sizes = [int(np.prod(shape(*dims))) for _, shape in PARAM_ORDER]
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def pack(values: dict[str, np.ndarray], dims) -> np.ndarray:
    parts = []
    for name, shape in PARAM_ORDER:
        arr = np.asarray(values[name], dtype=float)
        assert arr.shape == shape(*dims), (name, arr.shape, shape(*dims))
        parts.append(arr.ravel())
    return np.concatenate(parts)


NOT_EVALUATED = -99  # status of a sample row whose signals are still to be computed
