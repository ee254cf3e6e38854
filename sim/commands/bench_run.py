"""``spr bench run``: closed-loop real-time factor of a patrol (physics, all default sensors, perception,
SLAM, mapping, control) with the share of time per component, the loop's bound (each part of a simulated
second timed alone: physics, render passes, read-backs, noise, segmentations, casts) and the share of it
the loop reaches, and the mapping update cost against map size (10² … 10⁵ segments, log-log slope). A
table, or one JSON object with ``--json``."""

from __future__ import annotations

import typer

from sim.streams import emit_json, machine_readable


def register(cli) -> None:
    @cli.bench.command("run")
    @machine_readable("json_out")
    def bench_run(
        scenario: str | None = typer.Argument(None, help="scenario (default: the built-in lot)"),
        seconds: float = typer.Option(60.0, "--seconds", help="sim seconds of patrol to time"),
        segmenter: str | None = typer.Option(None, "--segmenter", help="cnn|classical"),
        pipelined: bool = typer.Option(
            False, "--pipelined", help="perception in a worker thread (stack.perception.workers = 2)"
        ),
        json_out: bool = typer.Option(False, "--json", help="print one JSON object"),
        skip_map: bool = typer.Option(
            False, "--skip-map-scaling", help="leave out the 10^5-segment map test"
        ),
    ) -> None:
        """Closed-loop real-time factor per component against its bound, and line-map update cost vs map
        size."""
        from mapping.line_map import bench_line_map
        from sim.bench.run import bench_patrol

        out = {"patrol": bench_patrol(scenario, seconds, segmenter, pipelined)}
        if not skip_map:
            out["line_map"] = bench_line_map()
        if json_out:
            emit_json(out)
            return
        from rich.console import Console
        from rich.table import Table

        p = out["patrol"]
        t = Table(title=f"spr bench run: {p['scenario']} ({p['segmenter']}), {p['sim_seconds']:.0f} s sim")
        t.add_column("component")
        t.add_column("wall [s]", justify="right")
        t.add_column("share", justify="right")
        for k, share in p["share"].items():
            t.add_row(k, f"{p['seconds'][k]:.2f}", f"{100 * share:.0f} %")
        t.add_row(
            "real-time factor (wall / CPU)",
            f"{p['real_time_factor_wall']:.2f}",
            f"{p['real_time_factor_cpu']:.2f}",
        )
        Console().print(t)
        b = p["bound"]
        t3 = Table(title="the bound: each part of one simulated second timed alone (wall / CPU)")
        t3.add_column("part")
        t3.add_column("ms / call", justify="right")
        t3.add_column("calls / s", justify="right")
        t3.add_column("ms / sim s", justify="right")
        for k, v in sorted(b["parts"].items(), key=lambda kv: -kv[1]["ms_per_sim_s"]):
            t3.add_row(
                k,
                f"{v['per_call_ms']:.3f} / {v['per_call_cpu_ms']:.3f}",
                f"{v['calls_per_s']:g}",
                f"{v['ms_per_sim_s']:.1f} / {v['per_call_cpu_ms'] * v['calls_per_s']:.1f}",
            )
        t3.add_row("sum", "", "", f"{b['ms_per_sim_s']:.1f} / {b['ms_per_sim_s_cpu']:.1f}")
        t3.add_row(
            "bound real-time factor", "", "", f"{b['real_time_factor']:.2f} / {b['real_time_factor_cpu']:.2f}"
        )
        t3.add_row(
            "share of the bound the loop reaches",
            "",
            "",
            f"{100 * b['share_reached']:.0f} % / {100 * b['share_reached_cpu']:.0f} %",
        )
        Console().print(t3)
        if "line_map" in out:
            lm = out["line_map"]
            t2 = Table(title="line map update cost")
            t2.add_column("segments", justify="right")
            t2.add_column("ms / update", justify="right")
            for n, s in zip(lm["sizes"], lm["seconds_per_update"]):
                t2.add_row(str(n), f"{1000 * s:.2f}")
            t2.add_row("log-log slope", f"{lm['loglog_slope']:.3f} (target ≤ 0.3)")
            Console().print(t2)
