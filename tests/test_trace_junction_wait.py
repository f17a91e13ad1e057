"""benchmarks/trace_junction_wait.py's gap-check summary: goes against a waiting gap check, and resumes."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from trace_junction_wait import gap_summary  # noqa: E402


def test_gap_summary_counts_goes_against_the_gap_check_and_lists_resumes():
    seq = [("go", 0.1, "go"), ("yield", 0.8, "wait"), ("hold", 0.3, "wait"), ("hold", 0.2, "wait"),
           ("go", 0.2, "wait"), ("going", 0.7, "wait"), ("go", 0.1, "wait"), ("go", 0.0, "go"),
           ("yield", 0.9, "go"), ("go", 0.1, "go")]
    rows = [{"yield_decision": d, "yield_prob": p, "gap_check": g, "speed_mps": float(i)}
            for i, (d, p, g) in enumerate(seq)]
    out = gap_summary(rows)
    # the gap check says go on the last 3 calls (7, 8 and 9), at 8 m/s on average
    assert out.pop("gap_go_streak_at_end") == 3 and out.pop("speed_since_last_wait_mps") == 8.0
    assert out["head_go_while_gap_waits"] == 3  # steps 4, 5 and 6
    assert out["resumes"] == [
        {"step": 4, "yield_prob": 0.2, "gap_check": "wait", "gap_go_after_steps": 3},  # the gap opens at step 7
        {"step": 9, "yield_prob": 0.1, "gap_check": "go", "gap_go_after_steps": 0},
    ]
    assert gap_summary([]) == {"head_go_while_gap_waits": 0, "resumes": [], "gap_go_streak_at_end": 0,
                               "speed_since_last_wait_mps": None}
