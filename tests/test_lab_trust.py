"""Lab mode refuses what it cannot trust (issue 21 item 5): a photo an earlier phase used
(same content, or older), a file still being written (waited for), held nodes away from
their command, a turnbuckle not turned. Photos are rendered from a simulated network
(RehearsalBench), so the truth of each is known; the operator is a script."""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_agent import protocol as p
from physics_server.camera import TrackingError
from physics_server.camera.image import write_image
from physics_server.lab import CameraBench, MeasuredService, RehearsalBench, make_setting
from physics_server.lab.cameras.folder import FolderCamera
from physics_server.lab.photos import PhotoLedger, Retake, frame_photo, load_photo
from physics_server.lab.record import LINES
from physics_server.lab.trust import HOLD_MULTIPLE, TRACKER_PRECISION_PX, hold_tolerance
from physics_server.scenes import load_scene
from physics_server.service import PhysicsService, Reply, fingerprint

RUN = "lab"
ROOT = Path(__file__).resolve().parents[1]
TRACKER_CM = 0.02


def _setup(sc):
    args = {"fingerprint": fingerprint(sc), "L": p.pack_f64(sc.network.L.tolist()), "solver": "auto",
            "noise": 0.0, "task_sets": [None], "ftol": 1e-10}
    return p.PhysicsCall(run=RUN, step=0, op="setup", args=args)


def _relax(task, phase="free", eta=1.0, **options):
    return p.RelaxRequest(run=RUN, step=1, task=task, phase=phase, eta=eta, ftol=1e-10, method="auto",
                          options={"deliver": True, **options})


def _ready(service):
    out = service.handle(_setup(service.scene))
    assert isinstance(out, Reply) and out.answer.ok, out
    return service


def _s(reply):
    return np.frombuffer(reply.answer.data["s"], dtype="<f8")


class ScriptedPhotographer:
    """The person at a folder camera: per question, an action on the folder, then Enter.

    Actions: "new" writes the photo of the setting asked about (rendered by the rehearsal
    bench), "none" writes nothing (Enter again: the folder's newest photo is an old one),
    "free" writes a fresh photo of the free state in place of the clamped one, "old" writes
    the setting's photo dated before the first photo taken and types its path."""

    def __init__(self, folder: Path, rehearsal: RehearsalBench, actions):
        self.folder, self.rehearsal, self.actions = folder, rehearsal, list(actions)
        self.setting, self.free_setting, self.written, self.said = None, None, 0, []
        # asked at the epoch: Enter may take any photo of the folder (as one taken within the
        # folder camera's second of grace would be), so the bench's own check must refuse it
        self.camera = FolderCamera(self.ask, self.said.append, str(folder), clock=lambda: 0.0)

    def capture(self, setting):
        self.setting = setting
        if setting.phase == "free":
            self.free_setting = setting
        return self.camera(setting)

    def ask(self, prompt: str) -> str:
        action = self.actions.pop(0)
        if action != "none":
            setting = self.free_setting if action == "free" else self.setting
            self.written += 1
            path = self.folder / f"IMG_{self.written:04d}.png"
            write_image(path, self.rehearsal._photo(setting)[0], compress_level=1)
            if action == "old":
                os.utime(path, (1.0e9, 1.0e9))
                return str(path)  # typed: the folder's newest would not offer it
        return ""


def _bench(tmp_path, actions, seed=0):
    sc = load_scene("symmetry", seed=seed)
    folder = tmp_path / "photos"
    folder.mkdir()
    person = ScriptedPhotographer(folder, RehearsalBench(sc, seed=seed, size=(960, 720)), actions)
    told: list[str] = []
    bench = CameraBench(sc, person.capture, told.append, retries=2)
    service = _ready(MeasuredService(RUN, sc, bench, tmp_path / "lab"))
    return sc, service, told, person


def _lines(tmp_path):
    return [json.loads(x) for x in (tmp_path / "lab" / LINES).read_text().splitlines()]


@pytest.mark.parametrize("stale, why", [("none", "the same picture as the one step 1 free"),
                                        ("old", "not after the photo step 1 free")])
def test_enter_without_a_new_photo_is_refused_and_taken_again(tmp_path, stale, why):
    sc, lab, told, person = _bench(tmp_path, ["new", stale, "new"])
    sim = _ready(PhysicsService(RUN, sc))
    task = sc.tasks()[0].name
    free = lab.handle(_relax(task))
    assert free.answer.success, free.answer.message
    clamped = lab.handle(_relax(task, "clamped", free=free.answer.data["state"]))
    assert clamped.answer.success, clamped.answer.message
    refusals = [t for t in told if t.startswith("  take it again")]
    assert len(refusals) == 1 and "not a new photo" in refusals[0] and why in refusals[0]
    lines = _lines(tmp_path)
    assert [ln["phase"] for ln in lines] == ["free", "clamped"]
    assert lines[1]["measured"].endswith(f"IMG_{person.written:04d}.png") and len(lines[1]["diagnostics"]["refused"]) == 1
    # what was accepted is the clamped state: the simulation's s within the tracker's error
    a = sim.handle(_relax(task))
    a2 = sim.handle(_relax(task, "clamped", free=a.answer.data["state"]))
    np.testing.assert_allclose(_s(clamped), _s(a2), atol=TRACKER_CM)


def test_a_clamped_photo_with_the_outputs_not_clamped_names_the_node_and_the_distance(tmp_path):
    sc, lab, told, person = _bench(tmp_path, ["new", "free", "new"])
    task = sc.tasks()[0]
    free = lab.handle(_relax(task.name))
    clamped = lab.handle(_relax(task.name, "clamped", free=free.answer.data["state"]))
    assert clamped.answer.success, clamped.answer.message
    refusal = next(t for t in told if t.startswith("  take it again"))
    x_free = lab._states[free.answer.data["state"]].x_measured
    seen = {int(n): (float(a), float(c), float(d)) for n, a, c, d in re.findall(
        r"clamp \w of node (\d+) \(\w+\) is at (-?[\d.]+) cm, commanded (-?[\d.]+) cm: ([\d.]+) cm off", refusal)}
    assert sorted(seen) == sorted(int(n) for n, _, _ in task.outputs)
    for node, axis, target in task.outputs:  # eta 1: clamped at the target, photographed at the free position
        at, commanded, off = seen[node]
        assert commanded == pytest.approx(target, abs=1e-3)
        assert at == pytest.approx(x_free[node, axis], abs=TRACKER_CM)
        assert off == pytest.approx(abs(target - x_free[node, axis]), abs=TRACKER_CM)
    assert "x the tracker's precision" in refusal


def test_held_nodes_off_by_more_than_the_tolerance_fail_after_the_retries(tmp_path):
    sc, lab, told, person = _bench(tmp_path, ["new", "free", "free", "free"])
    task = sc.tasks()[0].name
    free = lab.handle(_relax(task))
    out = lab.handle(_relax(task, "clamped", free=free.answer.data["state"]))
    assert not out.answer.success and "the held nodes are not where they were commanded" in out.answer.message
    assert len([t for t in told if t.startswith("  take it again")]) == 2
    assert len(_lines(tmp_path)) == 1  # only the free phase was measured


def test_a_turn_reported_done_but_not_made_is_asked_again():
    sc = load_scene("symmetry", seed=0)
    told: list[str] = []
    bench = RehearsalBench(sc, seed=0, lazy=1, retries=1, tell=told.append)
    L = {int(e): float(sc.network.L[e]) for e in sc.tunable}
    bench.turnbuckles(L)
    bench.turnbuckles({**L, 2: L[2] + 7 * 0.079})  # "done", seven half-turns, not turned
    assert bench.physics.tunable_L[list(sc.tunable).index(2)] == L[2]
    task = sc.tasks()[0]
    hold = sc.free_hold(task)
    m = bench.measure(make_setting(sc, 1, task, "free", hold.mask, hold.values, sc.network.positions))
    refusal = next(t for t in told if t.startswith("  take it again"))
    assert "a turnbuckle is not where its agent says: edge 2" in refusal and "turn it +7 half-turns (clockwise)" in refusal
    assert len(m.diagnostics["refused"]) == 1
    assert m.diagnostics["L_gap_max"] < 0.5 * 0.079  # the second photo shows it turned
    assert bench.physics.tunable_L[list(sc.tunable).index(2)] == L[2] + 7 * 0.079


def test_a_file_still_being_written_is_waited_for(tmp_path):
    sc = load_scene("symmetry", seed=0)
    frame = RehearsalBench(sc, seed=0)._photo(_free_setting(sc))[0]
    buf = io.BytesIO()
    from PIL import Image
    Image.fromarray(frame).save(buf, "PNG", compress_level=1)
    data = buf.getvalue()
    step = len(data) // 5 + 1
    chunks = [data[i:i + step] for i in range(0, len(data), step)]
    path = tmp_path / "growing.png"
    path.write_bytes(chunks[0])
    written = [1]

    def sleep(_seconds):  # the camera's transfer goes on while the bench waits
        if written[0] < len(chunks):
            with open(path, "ab") as fh:
                fh.write(chunks[written[0]])
            written[0] += 1
    photo = load_photo(path, sleep=sleep)
    assert written[0] == len(chunks)
    assert photo.digest == hashlib.sha256(data).hexdigest()
    np.testing.assert_array_equal(photo.frame, frame)
    # a file that stops growing before it is a whole image is refused, saying so
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(TrackingError, match=r"growing.png: not complete after 1 s: not a complete image yet"):
        load_photo(path, complete_s=1.0, sleep=lambda s: None)


def _free_setting(sc):
    task = sc.tasks()[0]
    hold = sc.free_hold(task)
    return make_setting(sc, 1, task, "free", hold.mask, hold.values, sc.network.positions)


def test_the_ledger_compares_content_and_time():
    ledger = PhotoLedger()
    a = frame_photo(np.zeros((4, 4, 3), np.uint8), "a", taken=100.0)
    ledger.check(a)
    ledger.use(a, "step 1 free")
    with pytest.raises(Retake, match="the same picture as the one step 1 free used"):
        ledger.check(frame_photo(np.zeros((4, 4, 3), np.uint8), "a again", taken=200.0))
    with pytest.raises(Retake, match="not after the photo step 1 free used"):
        ledger.check(frame_photo(np.ones((4, 4, 3), np.uint8), "older", taken=99.0))
    ledger.check(frame_photo(np.ones((4, 4, 3), np.uint8), "new", taken=101.0))


def test_the_stated_tolerance():
    # 10 x 0.2 px at the benchmark's 21.6 px/cm: 0.093 cm
    assert hold_tolerance(21.6) == pytest.approx(HOLD_MULTIPLE * TRACKER_PRECISION_PX / 21.6)
    assert hold_tolerance(21.6) == pytest.approx(0.0926, abs=1e-4)


def test_an_operator_who_does_not_turn_is_asked_again_in_a_run(tmp_path):
    out = tmp_path / "r"
    proc = subprocess.run([sys.executable, "-m", "supervisor.cli", "lab", "symmetry", "--rehearse", "--transport",
                           "inproc", "--lab-option", "lazy=2", "--lab-option", "retries=1", "--steps", "2",
                           "--out", str(out), "--json"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in (out / "lab" / LINES).read_text().splitlines()]
    refused = [r for ln in lines for r in ln["diagnostics"]["refused"]]
    assert refused and all("a turnbuckle is not where its agent says" in r for r in refused)
    assert max(ln["diagnostics"]["L_gap_max"] for ln in lines) < 0.5 * 0.079


@pytest.mark.parametrize("argv, words", [(["--camera", "webcam"], "unknown camera 'webcam'"),
                                         (["--camera-option", "device"], "camera option 'device' is not KEY=VALUE"),
                                         (["--hold-tolerance", "0"], "hold tolerance must be a multiple > 0")])
def test_a_bad_camera_choice_exits_2_with_one_line(argv, words, capsys):
    from supervisor.cli import main
    assert main(["lab", "symmetry", "--terminal", "stdio", "--no-record", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
