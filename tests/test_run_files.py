"""A run file is accepted only if it is its run's by content: its metadata, the digest of its data and its own
columns; a file that fails any of them (or does not read whole) is moved to rejected/ with its reason and
recomputed, never left to fail the next resume."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from granmpc.errors import ValidationError
from granmpc.study.campaign import (
    DIGEST,
    campaign_specs,
    check_run_file,
    data_digest,
    load_runs,
    run_campaign,
    write_run,
)
from granmpc.study.reproduction.config import StudyConfig


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("c")
    specs = campaign_specs(("granularity",), 2, StudyConfig(max_steps=4), code="test")
    run_campaign(specs, out, jobs=1, progress=False)
    files = [out / "runs" / f"{s.key}.parquet" for s in specs]
    return out, specs, files, [f.read_bytes() for f in files]


def _restore(campaign):
    out, specs, files, blobs = campaign
    for f, b in zip(files, blobs):
        f.write_bytes(b)
    for f in (out / "rejected").glob("*") if (out / "rejected").exists() else []:
        f.unlink()


def test_the_written_digest_is_the_digest_of_the_data_read_back(campaign):
    _restore(campaign)
    _, specs, files, _ = campaign
    for f, s in zip(files, specs):
        t = pq.read_table(f)
        assert t.schema.metadata[DIGEST.encode()].decode() == data_digest(t)
        assert check_run_file(f, s) is None


def _same_run(path, blob) -> None:
    """The file at ``path`` holds the run of ``blob``: the same states, inputs and statuses (timings aside)."""
    import io

    a, b = pq.read_table(path), pq.read_table(io.BytesIO(blob))
    for name in ("px", "vx", "py", "vy", "ax", "ay", "status", "seed", "run"):
        assert a.column(name).to_pylist() == b.column(name).to_pylist(), name


def _swap_data(campaign, recompute_digest: bool):
    """Run 0's file with run 1's data under run 0's metadata (the digest of run 0's data kept, or recomputed)."""
    _, specs, files, _ = campaign
    meta0 = pq.read_schema(files[0]).metadata
    data1 = pq.read_table(files[1])
    meta = dict(meta0)
    if recompute_digest:
        meta[DIGEST.encode()] = data_digest(data1).encode()
    pq.write_table(data1.replace_schema_metadata(meta), files[0])


@pytest.mark.parametrize("recompute, reason", [(False, "do not match the digest"),
                                               (True, "holds seed = [1] in its own column, not 0")])
def test_another_runs_data_under_this_runs_metadata_is_rejected_and_recomputed(campaign, recompute, reason):
    _restore(campaign)
    out, specs, files, blobs = campaign
    _swap_data(campaign, recompute)
    assert reason in check_run_file(files[0], specs[0])
    with pytest.raises(ValidationError, match=reason.replace("[", r"\[").replace("]", r"\]")):
        load_runs(out, specs)  # never counted as run 0
    res = run_campaign(specs, out, jobs=1, progress=False)
    assert [s.key for s in res.done] == [specs[0].key] and reason in res.rejected[specs[0].key]
    assert (out / "rejected" / files[0].name).exists()
    _same_run(files[0], blobs[0])  # recomputed: the same run
    assert [r.seed for r in load_runs(out, specs)] == [0, 1]


def test_damaged_data_pages_under_an_intact_footer_are_moved_aside_and_recomputed(campaign):
    _restore(campaign)
    out, specs, files, blobs = campaign
    raw = bytearray(blobs[0])
    footer = int.from_bytes(raw[-8:-4], "little") + 8  # the footer and its length: left intact
    for i in range(64, len(raw) - footer - 64, 97):  # garbage over the data pages
        raw[i] ^= 0xFF
    files[0].write_bytes(bytes(raw))
    pq.read_schema(files[0])  # the footer still reads: a metadata-only check would accept the file
    why = check_run_file(files[0], specs[0])
    assert why is not None
    res = run_campaign(specs, out, jobs=1, progress=False)
    assert specs[0].key in res.rejected and [s.key for s in res.done] == [specs[0].key]
    again = run_campaign(specs, out, jobs=1, progress=False)  # and the next resume has nothing to do
    assert not again.done and not again.rejected and len(again.skipped) == 2
    _same_run(files[0], blobs[0])


def test_a_result_that_is_not_its_specs_run_is_not_written(campaign, tmp_path):
    _restore(campaign)
    _, specs, files, _ = campaign
    other = pq.read_table(files[1])
    with pytest.raises(ValidationError, match="holds seed = \\[1\\] in its own column, not 0; not written"):
        write_run(other, specs[0], tmp_path)
    assert not list(tmp_path.glob("*.parquet"))
    assert json.loads(pq.read_schema(files[0]).metadata[b"granmpc_run_spec"])["seed"] == 0


def test_an_options_text_cannot_lead_a_run_file_out_of_its_folder():
    from granmpc.study.campaign import RunSpec

    spec = RunSpec(method="granularity", run=0, seed=0, disturbance="uniform", max_steps=4, group="g", solver="auto",
                   side_choice=True, scenario="robot_paper", scenario_hash="0" * 64, code="test",
                   factory="mylab.controllers:tuned", options=(("where", "../../../etc/x"), ("w", 0.5)))
    assert "/" not in spec.key and "\\\\" not in spec.key and "__.._.._.._etc_x-0.5000__" in spec.key
