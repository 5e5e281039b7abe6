"""The time table: measured rows, shares that sum to 1, BOG Table 10 beside the right stages."""

import math

import numpy as np
import pytest

from workers import stage_timings as st

MEASURED = {"wall_s": 3.0, "cpu_s": 5.0, "gpu_s": 0.0, "peak_rss_bytes": 2 << 20}


def rows(method="bakedsdf"):
    return [
        st.stage_row(
            method, "ingest", "ran", {**MEASURED, "wall_s": 1.0, "tasks": 1, "retries": 0}
        ),
        st.stage_row(method, "poses", "cached", {**MEASURED, "tasks": 1, "retries": 0}, "note"),
        st.stage_row(method, "field", "ran", {**MEASURED, "wall_s": 6.0, "tasks": 1, "retries": 2}),
        st.stage_row(method, "mesh", "not built", None),
    ]


def table(method="bakedsdf"):
    return st.build_timings(
        job_id="j", method=method, preset="tiny", status="incomplete", run_wall_s=11.0, rows=rows()
    )


def test_meter_measures_cpu_and_peak_memory():
    with st.task_meter(gpus=2.0) as measured:
        block = np.ones(64 << 20, dtype=np.uint8)  # 64 MiB, touched
        total = sum(i * i for i in range(200_000))
    assert block.sum() == 64 << 20 and total > 0
    assert measured["wall_s"] > 0 and measured["cpu_s"] > 0
    assert measured["gpu_s"] == pytest.approx(2.0 * measured["wall_s"])
    assert measured["peak_rss_bytes"] > 64 << 20


def test_shares_sum_to_one_and_unmeasured_rows_stay_null():
    timings = table()
    shares = [row["share"] for row in timings["stages"] if row["share"] is not None]
    assert math.isclose(sum(shares), 1.0)
    assert timings["stages"][2]["share"] == pytest.approx(0.6)
    mesh = timings["stages"][3]
    assert mesh["share"] is None and mesh["wall_s"] is None and mesh["tasks"] is None
    total = timings["total"]
    assert total["wall_s"] == 10.0 and total["cpu_s"] == 15.0 and total["retries"] == 2
    assert total["peak_rss_bytes"] == 2 << 20 and total["reference_hours"] == 60.1


def test_no_measured_stage_gives_zero_shares():
    only = [
        st.stage_row(
            "bakedsdf", "ingest", "ran", {**MEASURED, "wall_s": 0.0, "tasks": 1, "retries": 0}
        )
    ]
    timings = st.build_timings(
        job_id="j", method="bakedsdf", preset="t", status="ran", run_wall_s=0.0, rows=only
    )
    assert timings["stages"][0]["share"] == 0.0


def test_reference_hours_stand_beside_their_stages():
    assert st.stage_row("bakedsdf", "field", "ran", None)["reference_hours"] == pytest.approx(9.5)
    assert st.stage_row("bog", "proposal", "ran", None)["reference_hours"] == 2.4
    assert st.stage_row("bog", "field", "ran", None)["reference_hours"] == 7.1
    assert st.stage_row("bog", "mesh", "ran", None)["reference"][0]["hours"] == 20.7
    assert st.stage_row("bakedsdf", "poses", "ran", None)["reference_hours"] is None
    every = {entry for stages in st.REFERENCE.values() for entry in sum(stages.values(), ())}
    assert sum(hours for _, hours in every) == pytest.approx(st.REFERENCE_TOTAL_HOURS)


def test_format_rows_gives_strings_per_stage_and_a_total():
    lines = st.format_rows(table())
    assert len(lines) == 5 and all(len(line) == len(st.HEADERS) for line in lines)
    assert lines[0][:3] == ("ingest", "ran", "1.0 s")
    assert lines[2][8] == "60.0 %" and lines[2][-1] == "9.5"
    assert lines[3][2:9] == ("-",) * 7 and lines[3][-1] == "20.7"
    assert lines[4][0] == "total" and lines[4][-1] == "60.1"
    notes = st.format_notes(table())
    assert notes[0] == "poses: note"
    assert "field = Zip-NeRF optimisation 2.4 + BOG optimisation 7.1" in notes[1]
    assert notes[1].endswith("total 60.1")


@pytest.mark.parametrize(
    "seconds, text",
    [(None, "-"), (0.04, "0.0 s"), (59.94, "59.9 s"), (246, "4.1 m"), (7620, "2.1 h")],
)
def test_format_seconds(seconds, text):
    assert st.format_seconds(seconds) == text


def test_format_bytes():
    assert st.format_bytes(512 << 20) == "512 MiB"
    assert st.format_bytes(3 << 29) == "1.5 GiB"
    assert st.format_bytes(None) == "-"
