"""``spr bench perception``: per-stage latency of the camera pipeline at 640×480 on rendered lot frames,
classical segmenter and the CNN with 1 and 2 onnxruntime threads; OpenCV limited to one thread
(``cv2.setNumThreads(1)``) for the one-core figure. A table, or one JSON object with ``--json``."""

from __future__ import annotations

import typer

from sim.streams import emit_json, machine_readable


def register(cli) -> None:
    @cli.bench.command("perception")
    @machine_readable()
    def bench_perception(
        as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
        frames: int = typer.Option(6, "--frames", min=1, help="rendered frames to cycle through"),
        repeats: int = typer.Option(10, "--repeats", min=1, help="passes over the frames"),
        model: str = typer.Option("", "--model", help="ONNX segmenter; empty = assets/models/seg.onnx"),
    ) -> None:
        """Per-stage perception latency at 640x480: classical, CNN with 1 and 2 onnxruntime threads."""
        import os

        import cv2

        from perception.segmentation import ClassicalSegmenter
        from robot.stack import DEFAULT_MODEL
        from sim.bench.perception import bench_frames, bench_pipeline

        cv2.setNumThreads(1)
        path = model or str(DEFAULT_MODEL)
        fr = bench_frames(frames)
        h, w = fr[0][0].shape[:2]
        runs = {"classical": bench_pipeline(ClassicalSegmenter(), fr, repeats)}
        if os.path.isfile(path):
            from perception.cnn import OnnxSegmenter

            for t in (1, 2):
                runs[f"cnn_threads{t}"] = bench_pipeline(OnnxSegmenter(path, threads=t), fr, repeats)
        else:
            runs["cnn"] = f"model missing ({path})"
        result = {
            "resolution": f"{w}x{h}",
            "frames": len(fr),
            "repeats": repeats,
            "cv2_threads": 1,
            "cpu_count": os.cpu_count(),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "model": path,
            "latency_ms": runs,
            "targets_ms": {"total": 30.0, "segment(cnn)": 15.0, "ipm": 1.0, "hough": 5.0},
        }
        if as_json:
            emit_json(result)
            return
        from rich.console import Console
        from rich.table import Table

        ok = {k: v for k, v in runs.items() if isinstance(v, dict)}
        table = Table(
            title=f"spr bench perception ({w}x{h}, cv2 1 thread; median / p95 ms)", title_justify="left"
        )
        table.add_column("stage")
        for k in ok:
            table.add_column(k, justify="right")
        for st in next(iter(ok.values())):
            table.add_row(st, *[f"{v[st]['median']:.2f} / {v[st]['p95']:.2f}" for v in ok.values()])
        con = Console()
        con.print(table)
        for k, v in runs.items():
            if not isinstance(v, dict):
                con.print(f"[yellow]{k}: {v}[/yellow]")
