"""Stage manifests: complete means every listed output is there with its checksum, made from the
same config, stage version and upstream outputs."""

import hashlib

import pytest

from pipeline.config import preset
from workers import stage_manifest as sm
from workers.directory_store import DirectoryStore

JOB = "job-1"


@pytest.fixture()
def store(tmp_path):
    return DirectoryStore(tmp_path / "store")


def write_stage(store, folder="poses", upstream=None, config_digest="abc", version=1):
    store.put_bytes(sm.job_key(JOB, f"{folder}/poses.json"), b'{"ok": true}')
    store.put_bytes(sm.job_key(JOB, f"{folder}/sparse/cameras.bin"), b"\x00\x01\x02")
    store.put_bytes(sm.job_key(JOB, f"{folder}/{sm.SCRATCH}step_1.npz"), b"scratch")
    manifest = sm.build_manifest(
        store,
        JOB,
        "poses",
        folder,
        version=version,
        config_digest=config_digest,
        upstream=upstream or {"ingest": "d1"},
        figures={"num_registered": 3},
        timings={"wall_s": 1.5},
    )
    sm.write_manifest(store, folder, manifest)
    return manifest


def test_manifest_lists_outputs_with_their_checksums(store):
    manifest = write_stage(store)
    assert sorted(manifest["outputs"]) == ["poses/poses.json", "poses/sparse/cameras.bin"]
    expected = hashlib.sha256(b"\x00\x01\x02").hexdigest()
    assert manifest["outputs"]["poses/sparse/cameras.bin"] == {"sha256": expected, "size": 3}
    assert store.exists(sm.done_key(JOB, "poses"))
    assert sm.read_manifest(store, JOB, "poses") == manifest


def test_complete_when_everything_matches(store):
    write_stage(store)
    expected = {"version": 1, "config_digest": "abc", "upstream": {"ingest": "d1"}}
    assert sm.check_complete(store, JOB, "poses", **expected) is None
    assert sm.is_complete(store, JOB, "poses", **expected)


@pytest.mark.parametrize(
    "expected, reason",
    [
        ({"version": 2}, "stage version"),
        ({"config_digest": "other"}, "configuration changed"),
        ({"upstream": {"ingest": "d2"}}, "upstream"),
    ],
)
def test_stale_when_what_made_it_changed(store, expected, reason):
    write_stage(store)
    assert reason in sm.check_complete(store, JOB, "poses", **expected)


def test_corrupted_or_missing_output_is_incomplete(store):
    write_stage(store)
    store.put_bytes(sm.job_key(JOB, "poses/sparse/cameras.bin"), b"\x00\x01\x03")
    assert "cameras.bin does not match its checksum" in sm.check_complete(store, JOB, "poses")
    store.delete(sm.job_key(JOB, "poses/poses.json"))
    assert "poses/poses.json is missing" in sm.check_complete(store, JOB, "poses")


def test_no_or_unreadable_manifest_is_incomplete(store):
    assert sm.check_complete(store, JOB, "poses") == "no poses/done.json"
    store.put_bytes(sm.done_key(JOB, "poses"), b"{not json")
    assert sm.read_manifest(store, JOB, "poses") is None
    assert not sm.is_complete(store, JOB, "poses")


def test_clear_stage_keeps_only_scratch_state(store):
    write_stage(store)
    sm.clear_stage(store, JOB, "poses")
    left = [info.key for info in store.list(sm.job_prefix(JOB))]
    assert left == [sm.job_key(JOB, f"poses/{sm.SCRATCH}step_1.npz")]


def test_outputs_digest_follows_the_checksums(store):
    manifest = write_stage(store)
    reordered = {**manifest, "outputs": dict(reversed(list(manifest["outputs"].items())))}
    assert sm.outputs_digest(reordered) == sm.outputs_digest(manifest)
    changed = {**manifest, "outputs": {**manifest["outputs"], "poses/poses.json": {"sha256": "0"}}}
    assert sm.outputs_digest(changed) != sm.outputs_digest(manifest)


def test_config_hash_covers_only_the_named_sections():
    tiny = preset("tiny")
    more_steps = tiny.model_copy(update={"field": tiny.field.model_copy(update={"steps": 7})})
    assert sm.config_hash(tiny, ["poses", "seed"]) == sm.config_hash(more_steps, ["seed", "poses"])
    assert sm.config_hash(tiny, ["field"]) != sm.config_hash(more_steps, ["field"])


def test_stage_names_match_the_graphs():
    from workers.stage_graph import METHODS
    from workers.stage_names import STAGE_NAMES

    assert {m: tuple(s.name for s in g) for m, g in METHODS.items()} == STAGE_NAMES
