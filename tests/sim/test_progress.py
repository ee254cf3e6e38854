"""One progress mechanism: a bar on a terminal, periodic status lines elsewhere, nothing with quiet."""

import io

import pytest

from sim.progress import Progress, clock_text


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_off_a_terminal_one_status_line_per_period_and_one_at_the_end():
    clock, out = FakeClock(), io.StringIO()
    with Progress("spr run: patrol", stream=out, terminal=False, period=10.0, clock=clock) as p:
        for k in range(1, 26):  # 25 s of wall time, 2 s of sim per wall second
            clock.t += 1.0
            p.update(k / 50, sim_time=2.0 * k)
    lines = out.getvalue().splitlines()
    assert len(lines) == 3  # at 10 s, at 20 s, and the last one
    assert lines[0] == "spr run: patrol 20 %, sim 20.0 s, RTF 2.00, elapsed 0:10, ETA 0:40"
    assert lines[1] == "spr run: patrol 40 %, sim 40.0 s, RTF 2.00, elapsed 0:20, ETA 0:30"
    assert lines[2] == "spr run: patrol 50 %, sim 50.0 s, RTF 2.00, elapsed 0:25, done"


def test_counts_notes_and_a_restart_for_the_eta():
    clock, out = FakeClock(), io.StringIO()
    p = Progress("spr sweep s.toml:", 10, unit="runs", stream=out, terminal=False, clock=clock)
    p.restart(4, 10)  # 4 runs were done before: the rate counts this job's runs only
    clock.t += 60.0
    p.update(6, note="1 failed")
    assert p.status() == "6/10 runs, 1 failed, elapsed 1:00, ETA 2:00"
    p.print("run 5 (k) failed: boom")
    p.close(ok=False)
    p.close()  # once only
    assert out.getvalue().splitlines() == [
        "spr sweep s.toml: 6/10 runs, 1 failed, elapsed 1:00, ETA 2:00",
        "run 5 (k) failed: boom",
        "spr sweep s.toml: 6/10 runs, 1 failed, elapsed 1:00, stopped",
    ]


def test_unknown_total_shows_the_clock_without_an_eta():
    clock = FakeClock()
    p = Progress(
        "spr robot run (real):", None, time_label="t", stream=io.StringIO(), terminal=False, clock=clock
    )
    clock.t += 10.0
    p.update(15.0, sim_time=15.0)
    assert p.status() == "t 15.0 s, RTF 1.50, elapsed 0:10"


def test_quiet_writes_nothing_and_a_terminal_gets_a_bar_not_lines():
    out = io.StringIO()
    with Progress("spr record: patrol", stream=out, terminal=False, quiet=True, period=0.0) as p:
        p.update(0.5, sim_time=3.0)
    assert out.getvalue() == ""
    clock, tty = FakeClock(), io.StringIO()
    with Progress("spr run: patrol", stream=tty, terminal=True, period=0.0, clock=clock) as p:
        clock.t += 4.0
        p.update(0.5, sim_time=8.0)
        p.print("a [m] stays a [m]")  # no rich markup in messages
    text = tty.getvalue()  # the bar's last frame, drawn when it stops
    assert "spr run: patrol" in text and "sim 8.0 s" in text and "RTF 2.00" in text
    assert "a [m] stays a [m]" in text
    assert "\n".join(line for line in text.splitlines() if line.startswith("spr run: patrol 50 %")) == ""


def test_a_job_that_never_reported_leaves_no_line():
    out = io.StringIO()
    with pytest.raises(ValueError), Progress("spr robot patrol:", 2, unit="logs", stream=out, terminal=False):
        raise ValueError("refused before it started")
    assert out.getvalue() == ""


@pytest.mark.parametrize("s, text", [(0, "0:00"), (59.6, "1:00"), (61, "1:01"), (3725, "1:02:05")])
def test_clock_text(s, text):
    assert clock_text(s) == text
