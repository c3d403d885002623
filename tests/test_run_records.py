"""safe_marl.run_records: a finished run saved without its checkpoints comes back byte for byte; bad records
write nothing."""

import base64
import json
import lzma

import pytest

from safe_marl import run_records
from safe_marl.reproduction import RunSpec, done_file, run_dir, state, write_done

RUN = RunSpec("study_a", (("seed", "0"), ("agents", "2")), ("seed=0", "agents=2"))
OTHER = RunSpec("study_a", (("seed", "1"), ("agents", "2")), ("seed=1", "agents=2"))
PRINTS = {"study_a": "abc123abc123"}
BINARY = bytes(range(256))


def _finish(root, run, fingerprint="abc123abc123"):
    folder = run_dir(root, run)
    (folder / "checkpoints" / "epoch_001").mkdir(parents=True)
    (folder / "checkpoints" / "epoch_001" / "state.pt").write_bytes(b"\x80big")
    (folder / "metrics.jsonl").write_text('{"step": 1, "train/failures": 0.0}\n{"step": 2}\n')
    (folder / "run.json").write_text(json.dumps({"safety": "none", "seed": run.value("seed")}))
    (folder / "sub").mkdir()
    (folder / "sub" / "safety_model.pt").write_bytes(BINARY)
    write_done(root, run, {"fingerprint": fingerprint, "updates": 7})


def _tree(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _write_record(path, record):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(lzma.compress(json.dumps(record).encode()))


def test_a_saved_run_comes_back_whole_but_its_checkpoints_and_saving_again_changes_nothing(tmp_path):
    old, new, dest = tmp_path / "old", tmp_path / "new", tmp_path / "records"
    _finish(old, RUN)
    assert run_records.save(old, [RUN, OTHER], dest) == (1, 0)  # OTHER is not complete: no record
    assert [p.name for p in (dest / "study_a").iterdir()] == ["0__agents-2.json.xz"]
    saved = run_records.record_file(dest, RUN).read_bytes()
    assert run_records.save(old, [RUN], dest) == (0, 1)
    assert run_records.record_file(dest, RUN).read_bytes() == saved

    assert run_records.restore(dest, new, [RUN, OTHER], PRINTS) == (1, [])
    kept = {k: v for k, v in _tree(run_dir(old, RUN)).items() if not k.startswith("checkpoints/")}
    assert _tree(run_dir(new, RUN)) == kept and kept["sub/safety_model.pt"] == BINARY
    assert state(new, RUN, PRINTS["study_a"]).status == "complete"
    assert json.loads(done_file(new, RUN).read_text()) == {"fingerprint": "abc123abc123", "updates": 7}
    assert not (new / ".restore").exists() or not list((new / ".restore").iterdir())
    # a run already complete is left as it is
    assert run_records.restore(dest, new, [RUN], PRINTS) == (0, [])


def test_a_partial_run_is_replaced_and_a_stale_record_is_left_out(tmp_path):
    old, new, dest = tmp_path / "old", tmp_path / "new", tmp_path / "records"
    _finish(old, RUN)
    _finish(old, OTHER, fingerprint="0000stale000")
    run_records.save(old, [RUN, OTHER], dest, {"study_a": {"numpy": "2.4.6", "torch": "2.13.0"}})
    partial = run_dir(new, RUN)
    (partial / "checkpoints" / "epoch_000").mkdir(parents=True)
    (partial / "metrics.jsonl").write_text('{"step": 1}\n')
    assert state(new, RUN, PRINTS["study_a"]).status == "start"
    restored, notes = run_records.restore(dest, new, [RUN, OTHER], PRINTS,
                                          {"study_a": {"numpy": "2.4.7", "torch": "2.13.0"}})
    assert restored == 1
    assert len(notes) == 1 and "stale" in notes[0] and "0000stale000" in notes[0] and "abc123abc123" in notes[0]
    assert "versions differ: numpy 2.4.6 there, 2.4.7 here)" in notes[0]
    assert run_records.load(run_records.record_file(dest, RUN)).versions == {"numpy": "2.4.6", "torch": "2.13.0"}
    assert not (partial / "checkpoints").exists()
    assert (partial / "metrics.jsonl").read_text() == (run_dir(old, RUN) / "metrics.jsonl").read_text()
    assert not run_dir(new, OTHER).exists()


def _good(run=RUN):
    return {"format": run_records.FORMAT, "key": run.key, "done": {"fingerprint": "abc123abc123"},
            "files": {"metrics.jsonl": {"text": "{}\n"}}}


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(format="other/2"), "format 'other/2'; allowed: 'safe_marl-run-record/1'"),
    (lambda r: r["files"].update({"../../evil": {"text": "x"}}), "file name '../../evil' is not a relative path"),
    (lambda r: r["files"].update({"/etc/x": {"text": "x"}}), "file name '/etc/x' is not a relative path"),
    (lambda r: r["files"].update({"checkpoints/a": {"text": "x"}}), "nothing under checkpoints/"),
    (lambda r: r["files"].update({"a": {"base64": "***"}}), "file 'a': not valid base64"),
    (lambda r: r["files"].update({"a": {"text": "x", "base64": ""}}), "needs exactly one of 'text' or 'base64'"),
    (lambda r: r.pop("done"), "needs a string 'key', a 'done' object"),
    (lambda r: r.update(versions={"numpy": 2}), "'versions' must map package names to version strings"),
    (lambda r: r.update(key=OTHER.key), "holds run 'study_a__1__agents-2', but its name is that of run"),
])
def test_a_bad_record_is_named_in_one_line_and_no_run_is_written(tmp_path, change, message):
    dest, root = tmp_path / "records", tmp_path / "root"
    _write_record(run_records.record_file(dest, OTHER), _good(OTHER))  # a good record beside the bad one
    record = _good()
    change(record)
    _write_record(run_records.record_file(dest, RUN), record)
    with pytest.raises(ValueError) as info:
        run_records.restore(dest, root, [OTHER, RUN], PRINTS)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert "0__agents-2.json.xz" in str(info.value)
    assert not root.exists()  # the good record was not restored either: every record is checked first


def test_a_file_that_is_not_a_record_is_refused(tmp_path):
    path = tmp_path / "r.json.xz"
    path.write_bytes(b"not xz")
    with pytest.raises(ValueError, match="not an lzma"):
        run_records.load(path)
    path.write_bytes(lzma.compress(b"{nope"))
    with pytest.raises(ValueError, match="not JSON"):
        run_records.load(path)
    path.write_bytes(lzma.compress(b"[1, 2]"))
    with pytest.raises(ValueError, match="format 'list'"):
        run_records.load(path)


def test_text_and_binary_files_round_trip_through_load(tmp_path):
    path = tmp_path / "r.json.xz"
    record = _good()
    record["files"]["m.pt"] = {"base64": base64.b64encode(BINARY).decode()}
    _write_record(path, record)
    loaded = run_records.load(path)
    assert loaded.files == {"metrics.jsonl": b"{}\n", "m.pt": BINARY} and loaded.fingerprint == "abc123abc123"
