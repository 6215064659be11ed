#!/usr/bin/env python3
"""Reference PCA of synthetic BEV tensors with numpy.linalg.eigh, for the per-frame and frozen
fits of src/scene/pca.rs (unit test `pca::tests::matches_numpy_eigh`).

The tensors are not stored: both sides generate them from the same counter-based SplitMix64
stream (value i of stream `seed` is mix(seed + (i + 1) * GAMMA)), Box-Muller Gaussians from
consecutive pairs, and DCT-II directions, so a 100 x 100 x 512 case costs a few hundred bytes
of JSON instead of 20 MB. A checksum of each tensor is stored so the Rust side proves it built
the same numbers.

Cases (HWC, f32 values; covariance in f64, population normalisation, like the Rust fit):
  random           independent N(0, 1) channels (every eigenvalue close to the others)
  low_rank         three DCT directions with sd 4, 2.5, 1.5 plus N(0, 0.1^2) noise
  near_degenerate  sd 2.0, 1.995, 1.2 (the top two within 0.5 %) plus noise
  large_offset     low_rank on top of a per-channel offset of 1000 .. 2000
for C = 3, 16, 64 (200 x 200), 256 (128 x 128) and 512 (100 x 100).

Usage: python tools/pca/make_fixtures.py  (needs numpy; writes tests/fixtures/pca/eigh.json)
"""

import json
import pathlib

import numpy as np

GAMMA = np.uint64(0x9E3779B97F4A7C15)
M1 = np.uint64(0xBF58476D1CE4E5B9)
M2 = np.uint64(0x94D049BB133111EB)


def splitmix(seed: int, n: int) -> np.ndarray:
    i = np.arange(1, n + 1, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = np.uint64(seed) + i * GAMMA
        z = (z ^ (z >> np.uint64(30))) * M1
        z = (z ^ (z >> np.uint64(27))) * M2
    return z ^ (z >> np.uint64(31))


def uniform(seed: int, n: int) -> np.ndarray:
    """(0, 1): ((z >> 11) + 0.5) / 2^53."""
    return ((splitmix(seed, n) >> np.uint64(11)).astype(np.float64) + 0.5) / 2.0**53


def gaussian(seed: int, n: int) -> np.ndarray:
    u = uniform(seed, 2 * n)
    u1, u2 = u[0::2], u[1::2]
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def dct(c: int, k: int) -> np.ndarray:
    ch = np.arange(c, dtype=np.float64)
    v = np.cos(np.pi * (ch + 0.5) * k / c)
    return v * (np.sqrt(1.0 / c) if k == 0 else np.sqrt(2.0 / c))


SIZES = {3: 200, 16: 200, 64: 200, 256: 128, 512: 100}
KINDS = {
    "random": dict(sd=None, noise=1.0, offset=0.0),
    "low_rank": dict(sd=[4.0, 2.5, 1.5], noise=0.1, offset=0.0),
    "near_degenerate": dict(sd=[2.0, 1.995, 1.2], noise=0.1, offset=0.0),
    "large_offset": dict(sd=[4.0, 2.5, 1.5], noise=0.1, offset=1000.0),
}


def tensor(kind: str, c: int, side: int, seed: int) -> np.ndarray:
    """`side * side` pixels x `c` channels, float32 (the Rust test builds the same)."""
    k = KINDS[kind]
    n = side * side
    x = k["noise"] * gaussian(seed, n * c).reshape(n, c)
    if k["sd"] is not None:
        lat = gaussian(seed + 1, n * 3).reshape(n, 3)
        for j, sd in enumerate(k["sd"]):
            x += np.outer(lat[:, j] * sd, dct(c, j))
    if k["offset"]:
        x += k["offset"] * (1.0 + np.arange(c, dtype=np.float64) / c)
    return x.astype(np.float32)


def sign_normalised(v: np.ndarray) -> np.ndarray:
    """Largest |entry| positive (first on ties), the convention of PcaBasis."""
    i = int(np.argmax(np.abs(v)))
    return v if v[i] >= 0 else -v


def main() -> None:
    cases = []
    seed = 11
    for c, side in SIZES.items():
        for kind in KINDS:
            x = tensor(kind, c, side, seed)
            xd = x.astype(np.float64)
            cov = np.cov(xd, rowvar=False, bias=True).reshape(c, c)
            vals, vecs = np.linalg.eigh(cov)
            order = np.argsort(vals)[::-1]
            vals, vecs = vals[order], vecs[:, order]
            trace = float(np.trace(cov))
            top = min(4, c)
            cases.append(
                {
                    "kind": kind,
                    "channels": c,
                    "rows": side,
                    "cols": side,
                    "seed": seed,
                    "checksum": {
                        "sum": float(xd.sum()),
                        "sum_sq": float((xd * xd).sum()),
                        "first": [float(v) for v in x.reshape(-1)[:8]],
                    },
                    "explained": [float(v / trace) for v in vals[:top]],
                    "components": [
                        [round(float(t), 9) for t in sign_normalised(vecs[:, k])]
                        for k in range(min(3, c))
                    ],
                }
            )
            seed += 7
    out = pathlib.Path(__file__).resolve().parents[2] / "tests/fixtures/pca/eigh.json"
    out.write_text(
        json.dumps(
            {
                "generator": "tools/pca/make_fixtures.py",
                "numpy": np.__version__,
                "cases": cases,
            },
            indent=1,
        )
        + "\n"
    )
    print(f"wrote {len(cases)} cases to {out}")


if __name__ == "__main__":
    main()
