"""Line detection on the filtered BEV (DESIGN.md §9.5): OpenCV's progressive probabilistic Hough transform
(PPHT, ``cv2.HoughLinesP``) with its parameters in metres, returning fragments in ``base_link``.

A painted line several pixels wide gives several PPHT fragments (along its edges and centre, split at gaps);
``perception.clustering`` groups them back into one segment per line.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.camera import BevSpec


@dataclass(frozen=True)
class HoughConfig:
    """rho: distance resolution [m]; theta_deg: angle resolution [deg]; threshold: accumulator votes [-];
    min_length: shortest fragment [m]; max_gap: largest gap bridged inside a fragment [m].

    PPHT's cost grows with paint pixels x angle bins. theta_deg = 1.0 halves it, but its corridors then
    drift up to 0.5 deg off a line's true direction, and on the test scenes double lines 0.1 m apart merged
    in 3 of 40 layouts (0 of 40 at 0.5 deg). Hough on edge or ridge pixels only was faster still and
    lost lines."""

    rho: float = 0.02
    theta_deg: float = 0.5
    threshold: int = 20
    min_length: float = 0.3
    max_gap: float = 0.06


def detect_fragments(bev: np.ndarray, spec: BevSpec, config: HoughConfig = HoughConfig()) -> np.ndarray:
    """PPHT fragments of a binary BEV mask (nonzero = paint) as an (N,2,2) array of endpoints
    ``[[x0, y0], [x1, y1]]`` [m] in ``base_link``. An empty mask gives an empty (0,2,2) array.

    PPHT is randomised inside OpenCV (its own fixed-seed RNG, so repeatable for the same image).
    """
    m = spec.m_per_px
    mask = bev if bev.dtype == np.uint8 else (bev > 0).astype(np.uint8)
    found = cv2.HoughLinesP(
        mask,
        rho=max(config.rho / m, 1e-3),
        theta=np.radians(config.theta_deg),
        threshold=int(config.threshold),
        minLineLength=config.min_length / m,
        maxLineGap=config.max_gap / m,
    )
    if found is None:
        return np.zeros((0, 2, 2))
    seg = found.reshape(-1, 4).astype(np.float64)  # (col, row) pairs
    rc = np.column_stack((seg[:, 1], seg[:, 0], seg[:, 3], seg[:, 2])).reshape(-1, 2)
    return spec.bev_to_base(rc).reshape(-1, 2, 2)


def fragment_components(fragments: np.ndarray, labels: np.ndarray, spec: BevSpec) -> np.ndarray:
    """(N,) label of the connected paint component under each fragment's midpoint (0 if none), from the
    BEV label image ``labels`` (e.g. ``MaskFilter.apply_labelled``); input for ``cluster_fragments``."""
    f = np.asarray(fragments, dtype=np.float64).reshape(-1, 2, 2)
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    rc = np.rint(spec.base_to_bev(f.mean(axis=1))).astype(np.int64)
    rows, cols = labels.shape
    ok = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
    out = np.zeros(len(f), dtype=np.int64)
    out[ok] = labels[rc[ok, 0], rc[ok, 1]]
    return out
