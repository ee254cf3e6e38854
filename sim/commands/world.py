"""``spr world``: generate a lot and write world.xml, groundtruth.geojson, route.json and top.png."""

from __future__ import annotations

from pathlib import Path

import typer


def register(cli) -> None:
    @cli.app.command("world")
    def world(
        scenario: str | None = typer.Argument(
            None, help="scenario TOML (or a name in scenarios/); default: built in"
        ),
        out: Path = typer.Option(..., "--out", help="output folder"),
        seed: int | None = typer.Option(None, "--seed", help="override the scenario seed"),
        layout: str | None = typer.Option(
            None, "--layout", help="perpendicular|angled|parallel|cluster2x2|mixed|random"
        ),
        appearance: str | None = typer.Option(None, "--appearance", help="default|hard|varied"),
        from_geojson: Path | None = typer.Option(
            None,
            "--from-geojson",
            help="build the lot from this GeoJSON layout (docs/layout.md) instead of the generator",
        ),
    ) -> None:
        """Generate the scenario's lot: world.xml (+ asphalt.png), groundtruth.geojson, route.json, top.png.

        With a layout (``--from-geojson`` or the scenario's ``layout_file``) also ``layout.geojson``: the
        world's full layout (ground truth + structure + route), which imports back to the same world.
        """
        from mapping.geo import LocalProjection
        from robot.config import ConfigError
        from sim.runs.outputs import atomic_write_bytes, check_output_dir
        from sim.scenario import load_scenario, resolve_path, scenario_overrides
        from sim.world.build import build_world, render_start_views
        from sim.world.groundtruth import groundtruth_text, layout_text, route_text
        from sim.world.topview import top_png

        overrides = scenario_overrides(seed, layout, appearance)
        if from_geojson is not None:
            if layout is not None:
                raise ConfigError("--layout and --from-geojson exclude each other")
            from sim.world.layout import read_layout

            read_layout(
                from_geojson
            )  # a clean one-line error naming the file and feature, before anything else
            overrides["layout_file"] = str(from_geojson.resolve())
        check_output_dir(out)
        sc = load_scenario(resolve_path(scenario) if scenario else None, overrides)
        lot, _, spec = build_world(sc)
        proj = LocalProjection(sc.origin.lat, sc.origin.lon)
        # everything is computed before the first byte is written
        files: dict[str, bytes] = {name: data for name, data in (spec.assets or {}).items()}
        files["world.xml"] = spec.to_xml().encode()
        files["groundtruth.geojson"] = groundtruth_text(lot, proj).encode()
        files["route.json"] = route_text(lot).encode()
        if sc.layout_file:
            files["layout.geojson"] = layout_text(lot, proj).encode()
        files["top.png"] = top_png(lot)
        files.update(render_start_views(spec, sc, lot))
        for name, data in files.items():
            atomic_write_bytes(out / name, data)
        n_occ = len(lot.vehicles)
        typer.echo(
            f"{out}: {len(lot.spots)} spots ({n_occ} occupied), {len(lot.markings)} markings, "
            f"{len(lot.statics)} structures, route {len(lot.route)} waypoints; wrote {', '.join(files)}"
        )
