"""``rigd status``'s recorder line: the bytes held against the cap, what was pruned, a full disk."""

from __future__ import annotations

from rigd.client.verbs import recording_text


def test_the_recorder_line_names_the_budget_and_a_full_disk() -> None:
    rec = {
        "enabled": True,
        "recording": True,
        "path": "/var/lib/rigd/runs/x_pid",
        "rows_written": 100,
        "rows_dropped": 0,
        "rows_lost": 0,
        "rows_lost_total": 250,
        "total_mb": 3.5,
        "max_total_mb": 4.0,
        "pruned_runs": 7,
        "pruned_mb": 12.25,
        "disk_full": True,
        "disk_full_since": "2026-12-24T05:00:00Z",
        "error": "recording stopped: cannot write ...: No space left on device",
    }
    text = recording_text(rec)
    assert "on, /var/lib/rigd/runs/x_pid (100 rows, 0 dropped, 0 lost (250 since start))" in text
    assert "runs hold 3.5 of 4 MB, 7 pruned (12.25 MB)" in text
    assert "DISK FULL since 2026-12-24T05:00:00Z" in text and "No space left" in text
    quiet = recording_text({**rec, "rows_lost_total": 0, "pruned_runs": 0, "disk_full": False,
                            "error": None})  # fmt: skip
    assert quiet.endswith("(100 rows, 0 dropped, 0 lost); runs hold 3.5 of 4 MB")
