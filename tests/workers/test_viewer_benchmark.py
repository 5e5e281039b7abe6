"""`kiln bench viewer` in headless Chromium, at a tiny size: its rows, ratios and scene names."""

from pathlib import Path

from workers.viewer_benchmark import IMPLS, _case_name, benchmark_viewer


def test_scene_files_get_unique_row_names():
    taken = {"bakedsdf_sample_2x": b""}
    assert _case_name(Path("/r/jobs/lego_bog/export/scene.glb.gz"), taken) == "lego_bog"
    assert _case_name(Path("/tmp/my_scan.glb"), taken) == "my_scan"
    taken["lego_bog"] = b""
    assert _case_name(Path("/s/jobs/lego_bog/export/scene.glb"), taken) == "lego_bog_2"
    assert _case_name(Path("/s/bakedsdf_sample_2x.glb"), taken) == "bakedsdf_sample_2x_2"


def test_a_small_run_times_every_shader_on_both_models(chromium_executable):
    result = benchmark_viewer(size=(64, 48), frames=3, warmup=1, subdivisions=0)
    cases = {row["case"] for row in result["rows"]}
    assert cases == {"bakedsdf_sample_0x", "bog_sample_0x"}
    assert len(result["rows"]) == len(cases) * len(IMPLS)
    models = {row["case"]: row["model"] for row in result["rows"]}
    assert models["bakedsdf_sample_0x"] != models["bog_sample_0x"]
    assert all(row["frames"] == 3 and row["ms_per_frame"] > 0 for row in result["rows"])
    assert set(result["ratios"]) == {
        f"ms_per_frame.{case}.{impl}_over_plain"
        for case in cases
        for impl in ("kiln_sg", "kiln_sg_taa")
    }
