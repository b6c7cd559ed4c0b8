"""Progress lines of the long loops: counts, rate, time left; throttled off a terminal."""

from __future__ import annotations

import io

from pipeline.progress import Reporter


def test_plain_lines_are_throttled_and_carry_count_rate_and_time_left(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr("pipeline.progress.time.monotonic", lambda: clock[0])
    out = io.StringIO()
    with Reporter("eval libero@lada", total=80, unit="episodes", every_s=15, stream=out, tty=False) as r:
        for _ in range(10):                   # 10 episodes in 20 s: one line at t = 16 s
            clock[0] += 2.0
            r.advance()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2                    # the throttled one and the closing one
    assert lines[0] == "eval libero@lada: 8/80 episodes (10%), 0.50 episodes/s, 0m16s elapsed, ~2m24s left"
    assert lines[1] == "eval libero@lada: 10/80 episodes (12%), 0.50 episodes/s, 0m20s elapsed, ~2m20s left"


def test_unknown_total_and_finished_runs_report_no_time_left(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr("pipeline.progress.time.monotonic", lambda: clock[0])
    out = io.StringIO()
    with Reporter("demos render", unit="episodes", stream=out, tty=False) as r:
        clock[0] = 4.0
        r.advance(2)
    assert out.getvalue() == "demos render: 2 episodes, 0.50 episodes/s, 0m04s elapsed\n"
    done = Reporter("x", total=2, unit="steps", every_s=float("inf"), stream=io.StringIO(), tty=False).__enter__()
    clock[0] = 8.0
    done.advance(2)
    assert done.line() == "x: 2/2 steps (100%), 0.50 steps/s, 0m04s elapsed"


def test_a_terminal_gets_a_rich_bar_not_lines():
    out = io.StringIO()
    with Reporter("train", total=3, unit="steps", stream=out, tty=True) as r:
        assert r._bar is not None
        r.advance(3)
    assert "train" in out.getvalue() and "3/3" in out.getvalue()
