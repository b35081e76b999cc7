"""The LZF decoder of PCD binary_compressed data (compiled with numba; its own module so that reading headers and
bounds, as the planner does, never loads numba)."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def lzf_decode(src: np.ndarray, dst: np.ndarray) -> int:
    """Decode an LZF stream into dst (its exact expected size): bytes written, or a negative error code
    (-1 input ends inside a token, -2 output would overflow, -3 back-reference before the start)."""
    ip, op = 0, 0
    n_in, n_out = src.shape[0], dst.shape[0]
    while ip < n_in:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if ip + run > n_in:
                return -1
            if op + run > n_out:
                return -2
            dst[op:op + run] = src[ip:ip + run]
            ip += run
            op += run
        else:  # back-reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n_in:
                    return -1
                length += np.int64(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref = op - ((ctrl & 0x1F) << 8) - np.int64(src[ip]) - 1
            ip += 1
            length += 2
            if ref < 0:
                return -3
            if op + length > n_out:
                return -2
            for k in range(length):  # may overlap its own output: byte by byte
                dst[op + k] = dst[ref + k]
            op += length
    return op


LZF_ERRORS = {-1: "the stream ends inside a token", -2: "it expands past the declared size",
               -3: "a back-reference points before the start"}
