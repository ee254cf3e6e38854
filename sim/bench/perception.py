"""Per-stage latency of the camera pipeline at 640×480 on rendered lot frames: the classical segmenter and the
CNN with 1 and 2 onnxruntime threads, OpenCV on one thread (``spr bench perception``)."""

from __future__ import annotations


def bench_frames(n: int, seed: int = 0):
    """n rendered 640×480 frames (RGB, intrinsics, mount) of the patrol cameras in held-out lots."""
    from sim.eval.frames import EvalSpec, render_frames

    spec = EvalSpec(frames=n, seed=seed, frames_per_lot=n)
    return [(f.image, f.intrinsics, f.mount) for f in render_frames(spec)]


class _Mono:
    """Vehicle slot: footprints from the mask's vehicle pixels (the stack's default ``vehicles = camera``)."""

    def detect(self, mask, intrinsics, mount, depth=None):
        from perception.vehicles import detect_vehicles_mono

        return detect_vehicles_mono(mask, intrinsics, mount)


class _CpuTimed:
    """Segmenter proxy recording the process CPU time [s] of each ``segment`` call."""

    def __init__(self, seg):
        self.seg, self.cpu = seg, 0.0

    def segment(self, image):
        import time

        c0 = time.process_time()
        out = self.seg.segment(image)
        self.cpu = time.process_time() - c0
        return out


def bench_pipeline(segmenter, frames, repeats: int) -> dict:
    """Median and p95 [ms] per stage over ``repeats`` passes of every frame (one warm-up pass), with the
    monocular vehicle detector in the pipeline's vehicle slot (the stack's default). Also ``segment_cpu``
    and ``total_cpu``: process CPU time [ms] (all this process's threads), which a busy shared machine
    inflates less than wall time."""
    import time

    import numpy as np

    from perception.pipeline import Pipeline
    from robot.stack import PerceptionConfig, pipeline_config_for

    pipes = {}
    times: dict[str, list[float]] = {}
    segmenter = _CpuTimed(segmenter)
    for k in range(repeats + 1):
        for img, intr, mount in frames:
            key = mount
            if key not in pipes:
                pipes[key] = Pipeline(pipeline_config_for(mount, PerceptionConfig()), segmenter, _Mono())
            c0 = time.process_time()
            res = pipes[key].step(img, intr, mount)
            cpu = time.process_time() - c0
            if k == 0:
                continue
            for st, v in dict(res.timing, segment_cpu=segmenter.cpu, total_cpu=cpu).items():
                times.setdefault(st, []).append(1e3 * v)
    return {
        st: {"median": round(float(np.median(v)), 3), "p95": round(float(np.percentile(v, 95)), 3)}
        for st, v in times.items()
    }
