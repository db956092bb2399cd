"""Partial renders and their exact merge.

A render of repetitions [K, K + N) (``--first-repetition K --repetitions N``, the render setting
*First Repetition* with the repetition level N) draws exactly the particles that one render of all
the repetitions draws for those repetitions: repetition k's random stream depends on (seed, k) only
(the streaming kernels and ``ViewTables.offsets`` hash the absolute repetition index; the stored
sampler draws repetition k from ``SeedSequence(seed, spawn_key=(k,))``). What a merge needs per
pixel and channel is what the GPU's Welford update keeps, stored as extra EXR channels:

    stat.n.{R,G,B,A}       the count of repetitions (float32: exact below 2²⁴)
    stat.mean.{R,G,B,A}    the running mean (the R G B A channels, before any legend is drawn)
    stat.M2.{R,G,B,A}      Σ (x − mean)² over the repetitions
    stat.subvar.{R,G,B,A}  the subpixel variance of the part's first repetition (the error
                           estimate of a one-repetition image with Ls > 1)

and in the header ``pbvr.first_repetition``, ``pbvr.repetition_level`` (N), ``pbvr.scene_hash``
and the pieces of the scene's identity it hashes (``pbvr.id.*``: input file, field, TF, camera,
size, Ls, seed, radius, shading, path, surfaces, frame, ...).

:func:`merge` combines parts A, B by the parallel form of Welford's update (Chan, Golub and
LeVeque 1979), in float64:

    n = n_A + n_B,  δ = mean_B − mean_A,  mean = mean_A + δ·n_B/n,  M2 = M2_A + M2_B + δ²·n_A·n_B/n

then writes what a single run writes from its ensemble (:func:`.accumulation.standard_error`):
error = √(M2/((n − 1)·n)) for n ≥ 2; for n = 1 (one part of one repetition) √(subvar)/Ls, or 0.5
with Ls = 1. The subpixel variance kept is that of the merged ensemble's first repetition (the
part with the lowest K), as a single run keeps it; the depth is the nearest over the parts.

Stratified parts (``pbvr.sampling`` stratified) merge the same way: a part's
repetitions are those of one longer render, since the groups of G are counted from repetition 0.
The group means' statistics do not travel with the parts, so the merged error is the
per-repetition formula above, which correlated repetitions only inflate (conservative; a single
stratified run writes the group-based error, ``streaming.grouped_standard_error``).
"""
from __future__ import annotations

import os

import numpy as np

from . import exr
from .accumulation import (NO_ESTIMATE, RGBA, STAT_CHANNELS, STATS, EnsembleImage,  # noqa: F401  (merge.STAT_CHANNELS)
                           rms_error, stat_channels)
from .errors import PBVRError

# header keys that are not part of a scene's identity but of one run (summed or recomputed)
SUMMED = ("particles", "candidates", "render_s", "generate_s")


class MergeError(PBVRError):
    """Parts that do not fit together: one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


def _stack(chans: dict, name: str) -> np.ndarray:
    return np.stack([np.asarray(chans[f"{name}.{c}"], dtype=np.float64) for c in RGBA], axis=-1)


class Part:
    """One partial render read from an EXR file (or built from an image in memory)."""

    def __init__(self, name: str, chans: dict, header: dict):
        self.name = name
        self.header = header
        self.has_stats = all(k in chans for k in STAT_CHANNELS)
        self.first = int(header.get("pbvr.first_repetition", 0))
        self.count = int(header.get("pbvr.repetition_level", 0))
        self.shape = np.asarray(chans["R"]).shape
        if self.has_stats:
            self.n = _stack(chans, "stat.n")
            self.mean = _stack(chans, "stat.mean")
            self.m2 = _stack(chans, "stat.M2")
            self.subvar = _stack(chans, "stat.subvar")
        self.depth = np.asarray(chans["Z"], dtype=np.float32)

    @classmethod
    def from_image(cls, name: str, image: EnsembleImage) -> "Part":
        chans = {"R": image.rgba[..., 0], "Z": image.depth, **stat_channels(image)}
        return cls(name, chans, {f"pbvr.{k}": v for k, v in image.meta.items()})

    @classmethod
    def read(cls, path: str) -> "Part":
        if not os.path.isfile(path):
            raise MergeError([f"{path}: no such file"])
        try:
            chans, header = exr.read_exr(path)
        except Exception as exc:  # OpenEXR raises RuntimeError on a file that is not EXR
            raise MergeError([f"{path}: not a readable EXR file ({exc})"]) from None
        return cls(path, chans, header)

    @property
    def last(self) -> int:
        return self.first + self.count

    def identity(self) -> dict:
        return {k[len("pbvr.id."):]: self.header[k] for k in self.header if k.startswith("pbvr.id.")}


def check(parts: list[Part], expect: tuple[int, int] | None = None) -> list[Part]:
    """The parts in repetition order, or a :class:`MergeError` listing every problem."""
    problems = []
    if not parts:
        raise MergeError(["nothing to merge"])
    for p in parts:
        if not p.has_stats:
            problems.append(f"{p.name}: no merge channels (stat.n/mean/M2/subvar): render it with --stats or "
                            f"--first-repetition/--repetitions")
        elif "pbvr.scene_hash" not in p.header:
            problems.append(f"{p.name}: no scene identity in its header (pbvr.scene_hash)")
    if problems:
        raise MergeError(problems)
    ref = parts[0]
    for p in parts[1:]:
        if p.shape != ref.shape:
            problems.append(f"{p.name}: {p.shape[1]}x{p.shape[0]} pixels, but {ref.name} has "
                            f"{ref.shape[1]}x{ref.shape[0]}")
            continue
        if p.header["pbvr.scene_hash"] != ref.header["pbvr.scene_hash"]:
            a, b = ref.identity(), p.identity()
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            problems.append(f"{p.name}: a different scene than {ref.name} (differs in: {', '.join(diff) or 'scene hash'})")
    if problems:  # the repetitions of parts of different scenes say nothing more
        raise MergeError(problems)
    order = sorted(parts, key=lambda p: (p.first, p.last))
    for a, b in zip(order, order[1:]):
        if b.first < a.last:
            problems.append(f"{b.name}: repetitions [{b.first}, {b.last}) overlap {a.name}'s [{a.first}, {a.last})")
        elif b.first > a.last:
            problems.append(f"repetitions [{a.last}, {b.first}) are missing between {a.name} and {b.name}")
    if expect is not None and not problems:
        lo, hi = expect
        if order[0].first != lo or order[-1].last != hi:
            problems.append(f"the parts hold repetitions [{order[0].first}, {order[-1].last}), not [{lo}, {hi})")
    for p in order:
        n = np.unique(p.n)
        if len(n) != 1 or int(n[0]) != p.count:
            problems.append(f"{p.name}: its count channels ({', '.join(f'{v:g}' for v in n[:4])}) disagree with "
                            f"its header's {p.count} repetitions")
    if problems:
        raise MergeError(problems)
    return order


def merge(parts: list[Part], expect: tuple[int, int] | None = None) -> EnsembleImage:
    """One ensemble image from parts that fit together (see :func:`check`), as one run makes it."""
    order = check(parts, expect)
    n = order[0].n.copy()
    mean = order[0].mean.copy()
    m2 = order[0].m2.copy()
    for p in order[1:]:
        tot = n + p.n
        delta = p.mean - mean
        mean = mean + delta * (p.n / tot)
        m2 = m2 + p.m2 + delta * delta * (n * p.n / tot)
        n = tot
    subvar = order[0].subvar  # the first repetition's, as a single run keeps it
    depth = np.min(np.stack([p.depth for p in order]), axis=0)
    ls = int(order[0].header.get("pbvr.subpixel_level", 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(n >= 2, np.sqrt(np.maximum(m2, 0.0) / ((n - 1.0) * n)),
                       np.sqrt(np.maximum(subvar, 0.0)) / ls if ls > 1 else NO_ESTIMATE)
    mean32, err32 = mean.astype(np.float32), err.astype(np.float32)
    meta = {k[len("pbvr."):]: v for k, v in order[0].header.items() if k.startswith("pbvr.")}
    total = int(order[-1].last - order[0].first)
    for k in SUMMED:
        if all(f"pbvr.{k}" in p.header for p in order):
            vals = [p.header[f"pbvr.{k}"] for p in order]
            meta[k] = sum(int(v) for v in vals) if k in ("particles", "candidates") else float(sum(vals))
    meta.update({"first_repetition": order[0].first, "repetition_level": total,
                 "per_repetition_s": float(meta.get("render_s", 0.0)) / max(total, 1),
                 "rms_error": rms_error(err32), "reached_target": 0, "merged_parts": len(order),
                 "merged_ranges": ",".join(f"{p.first}:{p.last}" for p in order)})
    meta.pop("legend", None)
    image = EnsembleImage(rgba=mean32, error=err32, depth=depth, meta=meta)
    image.stats = {"n": n.astype(np.float32), "mean": mean32, "M2": m2.astype(np.float32),
                   "subvar": subvar.astype(np.float32)}
    return image


def merge_files(paths: list[str], expect: tuple[int, int] | None = None) -> EnsembleImage:
    problems, parts = [], []
    for path in paths:
        try:
            parts.append(Part.read(path))
        except MergeError as exc:
            problems += exc.problems
    if problems:
        raise MergeError(problems)
    return merge(parts, expect)
