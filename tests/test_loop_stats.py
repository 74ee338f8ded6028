"""The loop's one stats object: one name per figure everywhere, and a snapshot is one instant."""

from __future__ import annotations

import threading

from ys3am_edge.runtime.stats import COUNTERS, LoopStats


def test_every_counter_has_the_same_name_in_the_summary_the_metrics_and_nowhere_else():
    st = LoopStats(skipped=lambda: 7)
    st.frame_done(12.0, {"detect": 5.0, "geometry": 4.0}, stems=3, rejections={"low_score": 2}, over_ripe=1)
    st.add("targets_acked", 2)
    st.error("stage:geometry:ValueError")
    snap = st.snapshot(1.0)
    summary, metrics = snap.to_summary(), snap.to_metrics()
    for name in COUNTERS:
        assert summary[name] == metrics[f"ys3am_{name}_total"]
    assert summary["frames_skipped"] == metrics["ys3am_frames_skipped_total"] == 7
    assert summary["stems"] == 3 and summary["targets_acked"] == 2 and summary["rejections"] == {"low_score": 2}
    assert metrics['ys3am_errors_total{reason="stage:geometry:ValueError"}'] == 1
    assert summary["latency_ms"]["p50"] == 12.0 and summary["stage_ms"]["detect"]["p50"] == 5.0
    assert "frames 1 skipped 7 | stems 3" in snap.status_text(30.0)


def test_a_snapshot_never_sees_a_frame_half_counted():
    st = LoopStats()
    stop = threading.Event()
    torn = []

    def reader():
        while not stop.is_set():
            s = st.snapshot(windows=False)
            if s.counts["stems"] != 2 * s.counts["frames"] or s.counts["targets_over_ripe"] != s.counts["frames"]:
                torn.append(s.counts)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(20000):
            st.frame_done(10.0, {"detect": 1.0}, stems=2, over_ripe=1)
    finally:
        stop.set()
        t.join()
    assert torn == [] and st.snapshot().counts["frames"] == 20000


def test_an_unknown_counter_name_is_an_error_not_a_new_figure():
    import pytest

    with pytest.raises(KeyError, match="targets_ackd"):
        LoopStats().add("targets_ackd")
