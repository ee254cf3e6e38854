"""``spr tune speed|steering``: search PID gains in the twin and write them for the robot config."""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.app.command("tune")
    def tune_cmd(
        loop: str = typer.Argument(..., help="speed or steering"),
        method: str = typer.Option("grid", help="grid or optuna"),
        trials: int = typer.Option(16, min=1, max=10000, help="gain sets to try (besides the start gains)"),
        from_: Path | None = typer.Option(None, "--from", help="robot config / gains TOML to start from"),
        out: Path = typer.Option(
            ..., "--out", help="output folder (gains.toml, trials.csv, step_response.png)"
        ),
        seed: int = typer.Option(0, help="sensor-noise seed, the same for every trial"),
        short: bool = typer.Option(False, help="halve the test lengths (quick look)"),
        steps: str = typer.Option(
            "ramped", help="speed profile: ramped (2 m/s² set-point ramps) or raw steps"
        ),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
    ) -> None:
        """Closed-loop step and profile tests in the full MuJoCo model; best gains as a TOML snippet."""
        from robot.config import ConfigError

        if loop not in ("speed", "steering"):
            raise ConfigError(f"tune: loop: expected speed or steering, got {loop!r}")
        if method not in ("grid", "optuna"):
            raise ConfigError(f"tune: --method: expected grid or optuna, got {method!r}")
        if steps not in ("ramped", "raw"):
            raise ConfigError(f"tune: --steps: expected ramped or raw, got {steps!r}")
        if steps == "raw" and loop != "speed":
            raise ConfigError(
                "tune: --steps raw applies to the speed loop only (the steering profile is a cosine)"
            )
        raw = steps == "raw"
        from rich.console import Console
        from rich.table import Table

        from robot.config import RobotConfig, load_toml
        from sim.progress import Progress
        from sim.runs.outputs import check_output_dir, output_dir
        from sim.tune.outputs import write_outputs
        from sim.tune.search import tune

        check_output_dir(out)
        cfg = load_toml(RobotConfig, from_) if from_ is not None else RobotConfig()
        total = trials + 1
        with Progress(f"spr tune {loop}:", total, unit="trials", quiet=quiet) as bar:
            best = [float("inf")]

            def tick(trial) -> None:
                best[0] = min(best[0], trial.score.cost)
                bar.update(bar.done + 1, note=f"best cost {best[0]:.3g}")

            result = tune(cfg, loop, method, trials, seed=seed, short=short, progress=tick, raw_steps=raw)
        with output_dir(out) as tmp:
            write_outputs(tmp, cfg, result, short=short, seed=seed, raw_steps=raw)
        table = Table(title=f"spr tune {loop} ({method}, {len(result.trials)} trials)")
        table.add_column("")
        for name in ("start", "tuned"):
            table.add_column(name, justify="right")
        a, b = result.start, result.best
        for key in ("kp", "ki", "kd"):
            table.add_row(key, f"{getattr(a.gains, key):.4g}", f"{getattr(b.gains, key):.4g}")
        ra, rb = a.score.row(), b.score.row()
        for key in ra:
            table.add_row(key, f"{ra[key]:.4g}", f"{rb[key]:.4g}")
        Console().print(table)
        typer.echo(f"wrote {out / 'gains.toml'}, {out / 'trials.csv'}, {out / 'step_response.png'}")
