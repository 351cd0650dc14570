"""``format_rows``: text rows of numbers by array arithmetic (the PCD files' 300k rows a frame)."""

from __future__ import annotations

import numpy as np


def _digit_tables() -> dict[tuple[int, str], np.ndarray]:
    """Lookup tables of ``S{w}`` digit strings for 0 .. 10**w - 1 (w = 1, 2, 3): ``full`` with
    leading zeros; ``last`` (a number's last chunk) and ``inner`` (any other chunk) with the
    leading zeros as NUL bytes, ``inner`` all NUL for 0 and ``last`` keeping the final 0."""
    t = {}
    for w in (1, 2, 3):
        full = [f"{i:0{w}d}".encode() for i in range(10**w)]
        t[(w, "full")] = np.array(full, f"S{w}")
        t[(w, "last")] = np.array([f"{i:{w}d}".replace(" ", "\0").encode() for i in range(10**w)], f"S{w}")
        t[(w, "inner")] = np.array(
            [b"\0" * w] + [f"{i:{w}d}".replace(" ", "\0").encode() for i in range(1, 10**w)], f"S{w}"
        )
    return t


_DIGITS = _digit_tables()
_POW10 = 10.0 ** np.arange(
    -300, 301
)  # exact powers of ten where a float has them (pow() per element is slow)


def _int_segments(n: np.ndarray, width: int, *, pad: bool) -> list[np.ndarray]:
    """``S`` columns with the decimal digits of the non-negative int64 ``n`` (< 10**width), three
    per table lookup (integer division is the slow part). With ``pad`` the leading zeros are NUL
    bytes, which format_rows removes; the last digit is always shown."""
    k = -(-width // 3)
    top = width - 3 * (k - 1)
    chunks = []
    rest = n
    for _ in range(k - 1):
        rest, low = np.divmod(rest, 1000)
        chunks.append(low)
    chunks.append(rest)
    chunks.reverse()
    widths = [top] + [3] * (k - 1)
    if not pad:
        return [_DIGITS[(w, "full")][c] for w, c in zip(widths, chunks)]
    out = []
    zero_so_far = None
    for j, (w, c) in enumerate(zip(widths, chunks)):
        padded = _DIGITS[(w, "last" if j == k - 1 else "inner")][c]
        out.append(padded if zero_so_far is None else np.where(zero_so_far, padded, _DIGITS[(w, "full")][c]))
        zero_so_far = (c == 0) if zero_so_far is None else (zero_so_far & (c == 0))
    return out


def _scale10(v: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``v * 10**k`` for int arrays k within the float range's span (two table factors, each a
    power of ten that float64 holds: |k| up to ~640)."""
    a = np.clip(k, -300, 300)
    return v * _POW10[a + 300] * _POW10[np.clip(k - a, -300, 300) + 300]


def _const(text: bytes, n: int) -> np.ndarray:
    return np.broadcast_to(np.array(text, f"S{len(text)}"), (n,))


def format_rows(fields: list[tuple[str, np.ndarray, int]], sep: bytes = b" ", end: bytes = b"\n") -> bytes:
    """Text rows from columns, by array arithmetic: ``("f", v, d)`` is ``%.{d}f``, ``("e", v, d)``
    is ``%.{d}e`` (v > 0), ``("d", v, 0)`` is ``%d`` (v >= 0); all values finite. Matches
    Python's %-formatting except where the decimal rounding of a float sits within an ulp of a tie.
    Each row is a record of fixed-width byte fields; the padding NULs are dropped at the end."""
    n = len(fields[0][1])
    segs: list[np.ndarray] = []
    for j, (kind, v, d) in enumerate(fields):
        if j:
            segs.append(_const(sep, n))
        if kind == "f":
            v = np.asarray(v, np.float64)
            if n and not np.abs(v).max() * 10.0**d < 2.0**62:
                raise ValueError(
                    f"format_rows: %.{d}f of {np.abs(v).max():g} does not fit the int64 digit arithmetic"
                )
            scaled = np.rint(np.abs(v) * 10.0**d).astype(np.int64)
            ip, fp = np.divmod(scaled, 10**d)
            segs.append((np.signbit(v).astype(np.uint8) * np.uint8(ord("-"))).view("S1"))
            segs += _int_segments(ip, len(str(int(ip.max()))) if n else 1, pad=True)
            if d:
                segs.append(_const(b".", n))
                segs += _int_segments(fp, d, pad=False)
        elif kind == "e":
            v = np.asarray(v, np.float64)
            e = np.floor(np.log10(v)).astype(np.int64)
            for _ in range(2):  # log10 may be one off at a power of ten, and rounding may carry to 10.0
                m = np.rint(_scale10(v, d - e)).astype(np.int64)
                e = e + (m >= 10 ** (d + 1)) - (m < 10**d)
            lead, rest = np.divmod(np.rint(_scale10(v, d - e)).astype(np.int64), 10**d)
            segs += _int_segments(lead, 1, pad=False)
            if d:
                segs.append(_const(b".", n))
                segs += _int_segments(rest, d, pad=False)
            segs.append(_const(b"e", n))
            segs.append(np.where(e < 0, b"-", b"+").astype("S1"))
            hundreds, tens = np.divmod(np.abs(e), 100)  # at least two exponent digits, a third when needed
            segs.append(_DIGITS[(1, "inner")][hundreds])
            segs += _int_segments(tens, 2, pad=False)
        elif kind == "d":
            iv = np.asarray(v, np.int64)
            segs += _int_segments(iv, len(str(int(iv.max()))) if n else 1, pad=True)
        else:
            raise ValueError(f"unknown field kind {kind!r}")
    segs.append(_const(end, n))
    rec = np.empty(n, np.dtype([(f"f{j}", a.dtype) for j, a in enumerate(segs)]))
    for j, a in enumerate(segs):
        rec[f"f{j}"] = a
    flat = rec.view(np.uint8)
    return flat[flat != 0].tobytes()
