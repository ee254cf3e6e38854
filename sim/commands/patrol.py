"""``spr patrol``: every patrol of a scenario's timeline, then the multi-patrol inspection, scored against
the timeline (:func:`sim.runs.patrols.run_patrols`); ``--record`` also writes each patrol as a log that
``spr robot patrol`` replays into the same history."""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.app.command("patrol")
    def patrol(
        scenario: str = typer.Argument(
            "patrols_tiny", help="scenario TOML (or a name in scenarios/) with a [timeline]"
        ),
        out: Path = typer.Option(
            Path("out/patrol"), "--out", help="output folder (replaced when all patrols finished)"
        ),
        occupancy_source: str = typer.Option("fused", "--occupancy-source", help="camera|rgbd|lrf|fused"),
        patrols: int | None = typer.Option(None, "--patrols", help="override patrol.patrols"),
        seed: int | None = typer.Option(None, "--seed", help="override the scenario seed"),
        segmenter: str | None = typer.Option(None, "--segmenter", help="cnn|classical"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
        reinspect: Path | None = typer.Option(
            None,
            "--reinspect",
            help="redo the inspection of this spr patrol output (no simulation; SCENARIO ignored)",
        ),
        record: Path | None = typer.Option(
            None,
            "--record",
            help="also write each patrol's sensor frames to DIR/patrol_<k> (MCAP) + patrol_<k>.robot.toml",
        ),
        force: bool = typer.Option(
            False, "--force", help="replace --out even if it holds something else than an earlier output"
        ),
    ) -> None:
        """Run all patrols (each its own map, the lot's vehicles and sun at that time), align the maps,
        compare vehicles; write occupancy.csv, map.geojson (spot history), violations.csv, metrics.json,
        occupancy.png, report.md and patrol_<k>/ maps. A patrol that fails is left out of the history and
        named with its error (its traceback in patrol_<k>/traceback.txt): exit status 1."""
        from rich.console import Console

        from robot.config import ConfigError
        from sim.progress import Progress
        from sim.runs.outputs import check_output_dir
        from sim.runs.patrols import SOURCES, plan, run_patrols
        from sim.runs.patrols import reinspect as redo
        from sim.scenario import load_scenario, resolve_path, scenario_overrides

        if occupancy_source not in SOURCES:
            raise ConfigError(f"--occupancy-source: {occupancy_source!r} is not one of {'|'.join(SOURCES)}")
        check_output_dir(out, "patrol", force)
        console = Console(stderr=True)
        if reinspect is not None:
            if record is not None:
                raise ConfigError("--record: a reinspection runs no patrol, so there is nothing to record")
            ins, metrics, files = redo(reinspect, out, occupancy_source, force)
            _summary(console, out, occupancy_source, ins, metrics, files)
            return
        path = resolve_path(scenario)
        if not path.is_file():
            raise ConfigError(f"{path}: no such scenario file")
        overrides = scenario_overrides(seed, None, None, segmenter)
        if patrols is not None:
            overrides["patrol.patrols"] = patrols
        sc = load_scenario(path, overrides)
        n = len(plan(sc).patrols)  # validate the timeline before the progress appears
        with Progress("spr patrol:", quiet=quiet) as bar:
            sim_before = {0: 0.0}  # sim time of the patrols before patrol k [s]
            last = [0, 0.0]

            def tick(f: float, k: int, t: float) -> None:
                if k != last[0]:
                    sim_before[k] = sim_before[last[0]] + last[1]
                last[:] = [k, t]
                bar.update(f, sim_time=sim_before[k] + t, note=f"patrol {k + 1}/{n}")

            res = run_patrols(sc, out, occupancy_source, progress=tick, record=record, force=force)
        _summary(console, out, occupancy_source, res.inspection, res.metrics, res.files)
        if record is not None:
            console.print(f"logs of the patrols in {record}/ (replay: see patrol_0.robot.toml)")
        for f in res.failed:
            typer.echo(
                f"spr patrol: patrol {f.index} ({f.time}) failed: {f.error} "
                f"(traceback in {out / f'patrol_{f.index}' / 'traceback.txt'})",
                err=True,
            )
        if res.failed:
            raise typer.Exit(1)


def _summary(console, out, source, ins, metrics, files) -> None:
    from rich.table import Table

    h = metrics["history"]
    t = Table(title=f"spr patrol → {out}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    st, lt = h["states"], h["long_term"]
    t.add_row("patrols", str(len(metrics["patrols"])))
    t.add_row(
        "spots mapped / matched / GT", f"{len(ins.ref_polygons)} / {st['matched_spots']} / {st['gt_spots']}"
    )
    t.add_row(f"state accuracy ({source})", f"{st['accuracy']:.3f}")
    t.add_row("long-term precision / recall", f"{lt['precision']:.2f} / {lt['recall']:.2f}")
    for kind, v in h["same_vehicle_distance"].items():
        if v["n"]:
            t.add_row(
                f"same-vehicle distance, GT {kind} [m]",
                f"{v['mean_m']:.3f} (n={v['n']}, unknown {v['unknown']})",
            )
    for k, a in enumerate(metrics["alignment"]):
        if a:
            t.add_row(
                f"alignment {k}→{k - 1} dx,dy [m] dyaw [°] res [m]",
                f"{a['dx_m']:+.3f},{a['dy_m']:+.3f} {a['dyaw_deg']:+.2f} {a['residual_m']:.3f}",
            )
    wall = sum(p["wall_time_s"] for p in metrics["patrols"])
    t.add_row("wall time [s]", f"{wall:.0f}")
    console.print(t)
    console.print(f"wrote {', '.join(files)}")
