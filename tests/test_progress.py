"""Long steps report progress as a person reads it: a line per tenth with counts and time left (the real
lerobot-train's step counter, read from its log, is tested with the training in test_export.py)."""

from __future__ import annotations


def test_milestones_emit_one_line_per_tenth_with_time_left():
    from veritas_core.progress import Milestones

    lines, now = [], [0.0]
    show = Milestones(lines.append, clock=lambda: now[0])
    for step in range(0, 9001, 50):
        now[0] = step / 10  # 10 steps per second
        show("lerobot-train steps", step, 9000)
    assert len(lines) == 10
    assert lines[0] == "lerobot-train steps: 900/9000 (10%), 13:30 left"
    assert lines[-1] == "lerobot-train steps: 9000/9000 (100%), done in 15:00"
    show("lerobot-train steps", 9000, 9000)  # the end said twice is shown once
    assert len(lines) == 10


def test_milestones_keep_each_count_apart_and_ignore_empty_totals():
    from veritas_core.progress import Milestones

    lines = []
    show = Milestones(lines.append, parts=2, clock=lambda: 0.0)
    show("episodes", 0, 0)
    show("expert demonstrations", 5, 10)
    show("episodes", 3, 4)
    assert lines == ["expert demonstrations: 5/10 (50%)", "episodes: 3/4 (75%)"]
