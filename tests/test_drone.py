"""The drone link: the mapping file, every safety rule (against the djitellopy-sim simulator where it flies),
the UDP sink on 127.0.0.1, and the live loop driving the simulator (no person -> hover, Ctrl-C -> land,
a burst of commands -> rate limited, an exception or a lost link -> land)."""

import json
import socket

import numpy as np
import pytest

from jaxgest.serving import command_filter as commands
from jaxgest.serving import drone, live
from jaxgest.skeleton import layouts as skeleton

CLASSES = tuple(drone.MARSHALLING)


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def _sim():
    pytest.importorskip("djitellopySim")
    return drone.open_sink("sim", latency=False)


def _pilot(sink=None, clock=None, **safety):
    sink = sink or drone.StdoutSink()
    return drone.Pilot(
        sink,
        drone.read_actions(None, CLASSES),
        drone.Safety(**{"armed": True, **safety}),
        log=lambda r: None,
        clock=clock or Clock(),
    )


def _reasons(pilot):
    return [(r["action"], r["sent"], r["reason"].split(":")[0]) for r in pilot.records]


# --------------------------------------------------------------------------- the mapping file


def test_mapping_file_and_its_errors(tmp_path):
    f = tmp_path / "actions.txt"
    f.write_text("# my map\nLand: land\nMoveLeft: left 40   # cm\nHoldOver: stop\nLiftOff: takeoff\n")
    acts = drone.read_actions(f, CLASSES)
    assert acts == {
        "Land": drone.Action("land"),
        "MoveLeft": drone.Action("left", 40),
        "HoldOver": drone.Action("hover"),
        "LiftOff": drone.Action("takeoff"),
    }
    for text, msg in (
        ("Wave: land", "unknown class 'Wave'"),
        ("Land land", "expected 'class: action'"),
        ("Land: jump", "unknown action 'jump'"),
        ("MoveLeft: left", "needs one whole amount"),
        ("MoveLeft: left 900", "amount must be 20-500"),
        ("Land: land\nLand: hover", "mapped twice"),
    ):
        f.write_text(text)
        with pytest.raises(drone.ActionError, match=rf"^{f}:\d: .*{msg}"):
            drone.read_actions(f, CLASSES)
    with pytest.raises(drone.ActionError, match="give a mapping file"):
        drone.read_actions(None, ("a", "b"))
    with pytest.raises(drone.ActionError, match="cannot read"):
        drone.read_actions(tmp_path / "none.txt", CLASSES)


# --------------------------------------------------------------------------- the rules, on the simulator


def test_dry_run_sends_nothing_but_logs_what_it_would_send():
    sink = _sim()
    p = _pilot(sink, armed=False)
    p.command(1, "LiftOff")
    assert not sink.tello.is_flying  # nothing reached the drone
    assert p.records[0]["sent"] is False and p.records[0]["reason"].startswith("dry run, not armed")
    assert p.flying  # the dry run follows the states an armed run would be in
    p.land("end")
    assert p.records[-1]["action"] == "land" and not p.records[-1]["sent"]


def test_armed_rules_on_the_simulator_rate_height_and_states():
    clock, sink = Clock(), _sim()
    p = _pilot(sink, clock, max_rate=1.0, max_height_cm=130)
    assert not p.command(1, "MoveLeft")  # not flying yet
    assert p.command(2, "LiftOff") and sink.tello.is_flying
    assert not p.command(3, "LiftOff")  # already flying
    clock.t += 0.3
    assert not p.command(4, "MoveUpward")  # a burst: rate limited
    clock.t += 1.0
    assert p.command(5, "MoveUpward")  # 80 -> 110 cm
    clock.t += 1.0
    assert not p.command(6, "MoveUpward")  # 110 + 30 > 130: refused
    assert p.command(7, "HoldOver")  # hover is never rate limited
    assert sink.height_cm() == pytest.approx(110, abs=2)
    assert p.command(8, "Land") and not sink.tello.is_flying
    assert _reasons(p) == [
        ("left 30", False, "not flying (take off first)"),
        ("takeoff", True, "gesture"),
        ("takeoff", False, "already flying"),
        ("up 30", False, "rate limit"),
        ("up 30", True, "gesture"),
        ("up 30", False, "height limit"),
        ("hover", True, "gesture"),
        ("land", True, "gesture"),
    ]


def test_no_person_hovers_once_per_absence():
    clock = Clock()
    p = _pilot(clock=clock, no_person_s=2.0)
    p.command(0, "LiftOff")
    for k in range(1, 40):  # 0.1 s per frame, nobody from frame 10 to 29
        clock.t += 0.1
        p.frame(k, person_seen=not 10 <= k < 30, command=None)
    hovers = [r for r in p.records if r["action"] == "hover"]
    assert len(hovers) == 1 and hovers[0]["reason"].startswith("no person seen for 2.")
    assert hovers[0]["frame"] == 29


def test_lost_link_lands_and_refuses_everything_after():
    class Flaky(drone.StdoutSink):
        name, fail = "flaky", False

        def send(self, action):
            if self.fail and action.name != "land":
                raise drone.LinkError("no answer")

    sink, clock = Flaky(), Clock()
    p = _pilot(sink, clock)
    p.command(0, "LiftOff")
    sink.fail = True
    clock.t += 2
    assert not p.command(1, "MoveLeft")
    assert not p.flying and p.down_reason.startswith("link lost")
    assert [r["action"] for r in p.records[-2:]] == ["left 30", "land"] and p.records[-1]["sent"]
    clock.t += 2
    assert not p.command(2, "LiftOff") and p.records[-1]["reason"].startswith("landed for good")


def test_simulator_that_stops_answering_is_a_lost_link():
    sink = _sim()
    p = _pilot(sink)
    p.command(0, "LiftOff")

    def dead(*a):
        raise RuntimeError("Command 'left 30' was unsuccessful")

    sink.tello.move_left = dead
    p.clock.t += 2
    p.command(1, "MoveLeft")
    assert not sink.alive() and p.down_reason.startswith("link lost")
    assert not sink.tello.is_flying  # the pilot landed it


def test_udp_sink_sends_one_json_datagram_per_action():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    sink = drone.open_sink(f"udp://127.0.0.1:{rx.getsockname()[1]}")
    p = _pilot(sink)
    p.command(0, "LiftOff")
    p.clock.t += 2
    p.command(1, "MoveRight")
    got = [json.loads(rx.recv(1024)) for _ in range(2)]
    assert [(g["action"], g["amount"]) for g in got] == [("takeoff", None), ("right", 30)]
    sink.close()
    rx.close()
    with pytest.raises(drone.UserError, match="udp://HOST:PORT"):
        drone.open_sink("udp://nohost")


# --------------------------------------------------------------------------- the live loop drives the simulator


class ScriptedRec:
    """A recogniser whose probabilities follow a script (the loop's protocol: init_state, features, step)."""

    classes, stream = CLASSES, "openpose"

    def __init__(self, labels):
        self.labels = labels

    def init_state(self):
        return 0

    def features(self, kp):
        return skeleton.openpose_features(kp)

    def step(self, k, x):
        p = np.full(len(CLASSES), 0.01, np.float32)
        p[CLASSES.index(self.labels[min(k, len(self.labels) - 1)])] = 0.92
        return k + 1, p


def _frames(n, person=lambda k: True, interrupt_at=None, fail_at=None):
    kp = np.zeros((50, 3), np.float32)
    kp[1], kp[2], kp[5] = (500, 300, 0.9), (440, 300, 0.9), (560, 300, 0.9)
    for k in range(n):
        if k == interrupt_at:
            raise KeyboardInterrupt
        if k == fail_at:
            raise RuntimeError("camera unplugged")
        seen = person(k)
        yield live.LiveFrame(k, kp if seen else live.no_person(), int(seen))


def _run(frames, labels, clock, **safety):
    sink = _sim()
    pilot = _pilot(sink, clock, **safety)
    lines = []

    def emit(line):
        lines.append(line)
        clock.t += 1 / 30  # each frame takes a thirtieth of a second

    filt = commands.CommandFilter(CLASSES, commands.FilterConfig(threshold=0.8, frames=5, refractory=15))
    return live.run(ScriptedRec(labels), frames, filt, pilot=pilot, emit=emit), pilot, sink, lines


def test_live_loop_flies_the_simulator_and_lands_at_the_end():
    labels = ["LiftOff"] * 40 + ["MoveLeft"] * 40
    summary, pilot, sink, _ = _run(_frames(80), labels, Clock())
    sent = [(r["action"], r["reason"]) for r in pilot.records if r["sent"]]
    assert sent == [("takeoff", "gesture"), ("left 30", "gesture"), ("land", "end of stream")]
    assert summary["commands"] == [{"frame": 4, "command": "LiftOff"}, {"frame": 44, "command": "MoveLeft"}]
    assert not sink.tello.is_flying and summary["drone"]["sent"] == 3


def test_live_loop_hovers_without_a_person_and_lands_on_ctrl_c():
    frames = _frames(200, person=lambda k: k < 40, interrupt_at=150)
    summary, pilot, sink, _ = _run(frames, ["LiftOff"], Clock(), no_person_s=2.0)
    acts = [(r["action"], r["reason"].split(" for")[0]) for r in pilot.records]
    assert acts == [("takeoff", "gesture"), ("hover", "no person seen"), ("land", "Ctrl-C")]
    assert summary["stopped"] == "Ctrl-C" and not sink.tello.is_flying


def test_live_loop_rate_limits_a_burst_of_commands():
    # a command filter without refractory, a class change every 6 frames: a command every 6 frames (0.2 s)
    labels = ["LiftOff"] * 6 + [c for _ in range(4) for c in ("MoveLeft",) * 6 + ("MoveRight",) * 6]
    sink, clock = _sim(), Clock()
    pilot = _pilot(sink, clock, max_rate=1.0)
    filt = commands.CommandFilter(CLASSES, commands.FilterConfig(threshold=0.8, frames=5, refractory=0))

    def emit(line):
        clock.t += 1 / 30

    live.run(ScriptedRec(labels), _frames(len(labels)), filt, pilot=pilot, emit=emit)
    moves = [r for r in pilot.records if r["action"] in ("left 30", "right 30")]
    assert len(moves) == 8
    sent = [r["t"] for r in moves if r["sent"]]
    assert 1 <= len(sent) <= 3 and all(b - a >= 1.0 for a, b in zip(sent, sent[1:]))
    assert all(r["reason"].startswith("rate limit") for r in moves if not r["sent"])


def test_live_loop_lands_on_an_exception_and_on_the_land_key():
    sink = _sim()
    pilot = _pilot(sink, Clock())
    with pytest.raises(RuntimeError, match="camera unplugged"):
        live.run(
            ScriptedRec(["LiftOff"]),
            _frames(100, fail_at=50),
            commands.CommandFilter(CLASSES),
            pilot=pilot,
            emit=lambda l: None,
        )
    assert pilot.records[-1]["action"] == "land" and pilot.records[-1]["sent"]
    assert pilot.records[-1]["reason"] == "error: RuntimeError: camera unplugged" and not sink.tello.is_flying
    sink = _sim()
    pilot = _pilot(sink, Clock())
    live.run(
        ScriptedRec(["LiftOff"]),
        _frames(60),
        commands.CommandFilter(CLASSES),
        pilot=pilot,
        emit=lambda l: None,
        keys=lambda fr, line: "l" if fr.number == 30 else "",
    )
    assert [(r["action"], r["reason"]) for r in pilot.records if r["sent"]] == [
        ("takeoff", "gesture"),
        ("land", "land key"),
    ]
    assert not sink.tello.is_flying


def test_a_quiet_flight_gets_keep_alives_and_a_dead_one_lands():
    sink, clock = _sim(), Clock()
    p = _pilot(sink, clock)
    p.command(0, "LiftOff")
    calls = []
    sink.tello.send_keepalive = lambda: calls.append(clock.t)
    for k in range(1, 26):  # 25 s without a command
        clock.t += 1.0
        p.frame(k, person_seen=True, command=None)
    assert len(calls) == 2 and sink.tello.is_flying

    def dead():
        raise RuntimeError("no answer")

    sink.tello.send_keepalive = dead
    for k in range(26, 40):
        clock.t += 1.0
        p.frame(k, person_seen=True, command=None)
    assert p.down_reason.startswith("link lost: keep-alive") and not sink.tello.is_flying
