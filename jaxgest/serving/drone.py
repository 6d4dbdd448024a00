"""The drone link: gesture commands -> drone actions through a mapping file, behind safety rules.

    actions = drone.read_actions("actions.txt", classes)      # lines "Land: land", "MoveLeft: left 30", ...
    pilot = drone.Pilot(drone.open_sink("sim"), actions, drone.Safety(armed=True))
    pilot.frame(t, person_seen=True, command="MoveLeft")       # every frame; command from commands.CommandFilter
    pilot.land("Ctrl-C")                                       # the loop's finally: lands if flying

Sinks (``--sink``): ``stdout`` (the default: the JSON log lines are the output), ``udp://HOST:PORT``
(one JSON datagram per action, for a user's own robot), ``tello`` (a DJI Tello through ``djitellopy``,
``pip install -e '.[drone]'``) and ``sim`` (the local Tello simulator ``djitellopy-sim``, the same API).

Safety rules (``Safety``), each with the reason it logs:
- dry run unless ``armed``: every action is logged as it would be sent, and nothing reaches the sink;
- actions come only from the command filter's class names, through the mapping; an unmapped class,
  a move while landed, a takeoff while flying are refused;
- ``max_rate`` actions per second at most (a burst is refused, "rate limit"); land and hover never wait;
- ``max_height_cm``: an ``up`` that would pass it is refused; a ``down`` below ``min_height_cm`` too;
- nobody seen for ``no_person_s`` while flying: hover (once per absence);
- a keep-alive after ``KEEPALIVE_S`` without an action (a Tello lands by itself after 15 s of silence);
- land on ``land()``: Ctrl-C, the land key, an exception in the loop, a lost link (a sink that raises
  or reports itself down), and at the end of the stream.
Every action sent or refused is one log record: {"drone": {"t", "frame", "gesture", "action", "sent", "reason"}}.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from jaxgest.errors import UserError
from jaxgest.pose.extra import require

MOVES = {"up", "down", "left", "right", "forward", "back"}  # cm, 20-500 (the Tello SDK's range)
TURNS = {"cw", "ccw"}  # degrees, 1-360
SIMPLE = {"takeoff", "land", "hover", "none"}  # hover: zero velocity (SDK "stop"); none: never sent
ALIASES = {"stop": "hover", "backward": "back"}
KEEPALIVE_S = 10.0  # a Tello lands by itself after 15 s without a command: keep it up while the person is quiet
TAKEOFF_HEIGHT_CM = 80  # where a Tello hovers after takeoff, for the height limit when the sink reports none


class ActionError(UserError):
    """A mapping file or an action that cannot be read (names the file, the line and what is wrong)."""


class LinkError(RuntimeError):
    """The drone stopped answering: the pilot lands (if it can) and refuses everything after."""


@dataclasses.dataclass(frozen=True)
class Action:
    """One drone action: ``name`` (takeoff, land, hover, none, a move or a turn) and its amount (cm or degrees)."""

    name: str
    amount: int | None = None

    def __str__(self) -> str:
        return self.name if self.amount is None else f"{self.name} {self.amount}"


def parse_action(text: str) -> Action:
    """ "left 30" -> Action("left", 30); raises ``ActionError`` with what is wrong."""
    parts = text.split()
    if not parts:
        raise ActionError("empty action")
    name = ALIASES.get(parts[0].lower(), parts[0].lower())
    if name in SIMPLE:
        if len(parts) != 1:
            raise ActionError(f"{text!r}: {name} takes no amount")
        return Action(name)
    if name not in MOVES | TURNS:
        raise ActionError(f"{text!r}: unknown action {parts[0]!r}; known: {', '.join(sorted(SIMPLE | MOVES | TURNS))}")
    if len(parts) != 2 or not parts[1].isdigit():
        raise ActionError(f"{text!r}: {name} needs one whole amount ({'cm' if name in MOVES else 'degrees'})")
    amount, (lo, hi) = int(parts[1]), (20, 500) if name in MOVES else (1, 360)
    if not lo <= amount <= hi:
        raise ActionError(f"{text!r}: {name} amount must be {lo}-{hi}")
    return Action(name, amount)


# the thesis's nine helicopter-marshalling signals (jaxgest.data.synthetic's classes)
MARSHALLING = {
    "HoldOver": "hover",
    "Land": "land",
    "LiftOff": "takeoff",
    "MoveDownward": "down 30",
    "MoveForward": "forward 30",
    "MoveLeft": "left 30",
    "MoveRight": "right 30",
    "MoveUpward": "up 30",
    "ReleaseSlingLoad": "hover",
}


def read_actions(path: str | Path | None, classes: Sequence[str]) -> dict[str, Action]:
    """The class -> action map of a mapping file (lines ``class: action``, ``#`` comments), or with ``path``
    None the built-in map of the helicopter-marshalling classes. Every class named must be one of ``classes``."""
    if path is None:
        if not set(classes) & set(MARSHALLING):
            raise ActionError(f"no built-in actions for the classes {list(classes)}: give a mapping file (--actions)")
        return {c: parse_action(a) for c, a in MARSHALLING.items() if c in classes}
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ActionError(f"{path}: cannot read the mapping file: {getattr(e, 'strerror', None) or e}") from e
    out: dict[str, Action] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, colon, action = line.partition(":")
        name = name.strip()
        if not colon or not name:
            raise ActionError(f"{path}:{n}: expected 'class: action', got {line!r}")
        if name not in classes:
            raise ActionError(f"{path}:{n}: unknown class {name!r}; the model's classes: {', '.join(classes)}")
        if name in out:
            raise ActionError(f"{path}:{n}: class {name!r} mapped twice")
        try:
            out[name] = parse_action(action)
        except ActionError as e:
            raise ActionError(f"{path}:{n}: {e}") from None
    if not out:
        raise ActionError(f"{path}: maps no class to an action")
    return out


# --------------------------------------------------------------------------- sinks


class Sink(Protocol):
    name: str

    def send(self, action: Action) -> None: ...  # raises LinkError when the drone does not answer

    def height_cm(self) -> int | None: ...  # None: the sink cannot tell

    def alive(self) -> bool: ...

    def close(self) -> None: ...


class StdoutSink:
    """The default: nothing leaves the process; the pilot's JSON log lines on stdout are the commands."""

    name = "stdout"

    def send(self, action: Action) -> None:
        pass

    def height_cm(self) -> int | None:
        return None

    def alive(self) -> bool:
        return True

    def close(self) -> None:
        pass


class UdpSink:
    """One JSON datagram per action ({"action", "amount", "t"}) to HOST:PORT, for a user's own robot."""

    def __init__(self, host: str, port: int):
        self.name, self.address = f"udp://{host}:{port}", (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, action: Action) -> None:
        msg = json.dumps({"action": action.name, "amount": action.amount, "t": time.time()}).encode()
        try:
            self._sock.sendto(msg, self.address)
        except OSError as e:
            raise LinkError(f"{self.name}: {e.strerror or e}") from e

    def height_cm(self) -> int | None:
        return None

    def alive(self) -> bool:
        return True

    def close(self) -> None:
        self._sock.close()


class TelloSink:
    """A djitellopy ``Tello`` (the real drone) or a djitellopy-sim ``Tello`` (the simulator): the same API."""

    def __init__(self, tello: Any, name: str):
        self.tello, self.name = tello, name
        self._down = False

    def send(self, action: Action) -> None:
        t = self.tello
        calls: dict[str, Callable[[], Any]] = {
            "takeoff": t.takeoff,
            "land": t.land,
            "hover": lambda: t.send_rc_control(0, 0, 0, 0),
            "up": lambda: t.move_up(action.amount),
            "down": lambda: t.move_down(action.amount),
            "left": lambda: t.move_left(action.amount),
            "right": lambda: t.move_right(action.amount),
            "forward": lambda: t.move_forward(action.amount),
            "back": lambda: t.move_back(action.amount),
            "cw": lambda: t.rotate_clockwise(action.amount),
            "ccw": lambda: t.rotate_counter_clockwise(action.amount),
        }
        try:
            calls[action.name]()
        except Exception as e:  # djitellopy raises its TelloException (or an OSError) when the drone does not answer
            self._down = True
            raise LinkError(f"{self.name}: {action} failed: {e}") from e

    def keepalive(self) -> None:
        try:
            self.tello.send_keepalive()
        except Exception as e:  # no answer: a lost link
            self._down = True
            raise LinkError(f"{self.name}: keep-alive failed: {e}") from e

    def height_cm(self) -> int | None:
        try:
            return int(self.tello.get_height())
        except Exception:  # a state packet that did not come: unknown, not a crash
            return None

    def alive(self) -> bool:
        return not self._down

    def close(self) -> None:
        end = getattr(self.tello, "end", None)
        if callable(end):
            try:
                end()
            except Exception:  # closing a link that is already gone
                pass


def open_sink(spec: str, *, visual: bool = False, latency: bool = True) -> Sink:
    """``stdout``, ``udp://HOST:PORT``, ``tello`` (connects to the drone) or ``sim`` (``visual``: the simulator's
    pygame window; ``latency``: its simulated 0.1-0.5 s command latency)."""
    if spec == "stdout":
        return StdoutSink()
    if spec.startswith("udp://"):
        host, _, port = spec[len("udp://") :].rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UserError(f"--sink {spec}: expected udp://HOST:PORT")
        return UdpSink(host.strip("[]"), int(port))
    if spec == "tello":
        djitellopy = require("djitellopy", "drone", "--sink tello")
        djitellopy.Tello.LOGGER.setLevel("WARNING")  # its per-command INFO lines; the pilot logs every action
        tello = djitellopy.Tello()
        try:
            tello.connect()
        except Exception as e:  # no drone on the Wi-Fi
            raise UserError(f"--sink tello: cannot connect to the Tello ({e}); join its Wi-Fi first") from e
        return TelloSink(tello, "tello")
    if spec == "sim":
        os.environ.setdefault(
            "PYGAME_HIDE_SUPPORT_PROMPT", "1"
        )  # pygame's greeting on stdout would break the JSON lines
        sim = require("djitellopySim", "sim", "--sink sim")
        sim.Tello.LOGGER.setLevel("WARNING")
        tello = sim.Tello(start_visual=visual)
        tello.is_latency = latency
        tello.is_windy = False
        tello.connect(wait_for_state=False)
        return TelloSink(tello, "sim")
    raise UserError(f"--sink {spec!r}: expected stdout, udp://HOST:PORT, tello or sim")


# --------------------------------------------------------------------------- the pilot: safety rules


@dataclasses.dataclass(frozen=True)
class Safety:
    """The rules between the command filter and the drone (see the module docstring)."""

    armed: bool = False
    max_rate: float = 1.0  # actions per second
    no_person_s: float = 2.0  # hover after this long without a person
    max_height_cm: int = 200
    min_height_cm: int = 30

    def __post_init__(self):
        if self.max_rate <= 0 or self.no_person_s <= 0:
            raise UserError(f"need max_rate > 0 and no_person_s > 0, got {self.max_rate}, {self.no_person_s}")
        if not 0 <= self.min_height_cm < self.max_height_cm:
            raise UserError(f"need 0 <= min height ({self.min_height_cm}) < max height ({self.max_height_cm})")


def print_log(record: dict[str, Any]) -> None:
    print(json.dumps({"drone": record}), flush=True)


class Pilot:
    """Applies ``Safety`` to every action and logs each one, sent or refused, with its reason."""

    def __init__(
        self,
        sink: Sink,
        actions: Mapping[str, Action],
        safety: Safety = Safety(),
        *,
        log: Callable[[dict[str, Any]], None] = print_log,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.sink, self.actions, self.safety, self.log, self.clock = sink, dict(actions), safety, log, clock
        self.flying = False
        self.down_reason: str | None = None  # set once the pilot has landed for good (link lost, stop)
        self.height: int | None = None  # dead reckoning when the sink cannot tell
        self.last_sent: float | None = None
        self.last_person = clock()
        self.hovering_for_absence = False
        self.records: list[dict[str, Any]] = []

    # ---- what the loop calls

    def frame(self, frame: int, *, person_seen: bool, command: str | None) -> None:
        """One processed frame: the no-person rule, the link check, then the command (a class name) if any."""
        now = self.clock()
        if person_seen:
            self.last_person, self.hovering_for_absence = now, False
        if self.down_reason is None and not self.sink.alive():
            self._lose_link(frame, "the sink reports the link down")
        if self.flying and not self.hovering_for_absence and now - self.last_person >= self.safety.no_person_s:
            self.hovering_for_absence = True
            self._do(frame, None, Action("hover"), f"no person seen for {now - self.last_person:.1f} s", safety=True)
        if (
            self.flying
            and self.safety.armed
            and self.down_reason is None
            and now - (self.last_sent or now) >= KEEPALIVE_S
        ):
            self._keepalive(frame, now)
        if command is not None:
            self.command(frame, command)

    def command(self, frame: int, gesture: str) -> bool:
        """The command filter's class: its mapped action, sent if every rule allows it; True if sent."""
        action = self.actions.get(gesture)
        if action is None:
            return self._refuse(frame, gesture, None, "no action mapped to this class")
        if action.name == "none":
            return self._refuse(frame, gesture, action, "mapped to none")
        if self.down_reason is not None:
            return self._refuse(frame, gesture, action, f"landed for good ({self.down_reason})")
        if action.name == "land":
            return self._do(frame, gesture, action, "gesture", safety=True)
        if action.name == "takeoff" and self.flying:
            return self._refuse(frame, gesture, action, "already flying")
        if action.name != "takeoff" and not self.flying:
            return self._refuse(frame, gesture, action, "not flying (take off first)")
        now = self.clock()
        if action.name != "hover" and self.last_sent is not None and now - self.last_sent < 1.0 / self.safety.max_rate:
            return self._refuse(
                frame,
                gesture,
                action,
                f"rate limit: {now - self.last_sent:.2f} s since the last action "
                f"(at most {self.safety.max_rate:g} per second)",
            )
        if action.name in ("up", "down"):
            h = self._height()
            to = h + action.amount if action.name == "up" else h - action.amount
            if action.name == "up" and to > self.safety.max_height_cm:
                return self._refuse(
                    frame,
                    gesture,
                    action,
                    f"height limit: at {h} cm, up {action.amount} would reach {to} > {self.safety.max_height_cm} cm",
                )
            if action.name == "down" and to < self.safety.min_height_cm:
                return self._refuse(
                    frame,
                    gesture,
                    action,
                    f"height limit: at {h} cm, down {action.amount} would reach {to} < {self.safety.min_height_cm} cm",
                )
        return self._do(frame, gesture, action, "gesture")

    def land(self, reason: str, frame: int | None = None) -> None:
        """Land now if flying (Ctrl-C, the land key, an exception, the end of the stream); refuse everything after."""
        if self.flying:
            self._do(frame, None, Action("land"), reason, safety=True)
        if self.down_reason is None:
            self.down_reason = reason

    def close(self) -> None:
        self.sink.close()

    # ---- internals

    def _keepalive(self, frame, now: float) -> None:
        keep = getattr(self.sink, "keepalive", None)
        self.last_sent = now
        if keep is None:
            return
        try:
            keep()
        except LinkError as e:
            self._record(frame, None, None, False, f"link lost: keep-alive: {e}")
            self._lose_link(frame, f"keep-alive: {e}")

    def _height(self) -> int:
        h = self.sink.height_cm() if self.safety.armed else None
        return h if h is not None else (self.height if self.height is not None else TAKEOFF_HEIGHT_CM)

    def _record(self, frame, gesture, action, sent, reason) -> None:
        rec = {
            "t": round(self.clock(), 4),
            "frame": frame,
            "gesture": gesture,
            "action": str(action) if action else None,
            "sent": sent,
            "reason": reason,
            "sink": self.sink.name,
        }
        self.records.append(rec)
        self.log(rec)

    def _refuse(self, frame, gesture, action, reason) -> bool:
        self._record(frame, gesture, action, False, reason)
        return False

    def _do(self, frame, gesture, action: Action, reason: str, *, safety: bool = False) -> bool:
        if not self.safety.armed:
            self._record(frame, gesture, action, False, f"dry run, not armed (would send: {reason})")
            self._track(action)  # the dry run follows the same states, so its log shows what an armed run would do
            return False
        try:
            self.sink.send(action)
        except LinkError as e:
            self._record(frame, gesture, action, False, f"link lost: {e}")
            self._lose_link(frame, str(e), tried=action)
            return False
        self._track(action)
        self._record(frame, gesture, action, True, reason)
        return True

    def _track(self, action: Action) -> None:
        self.last_sent = self.clock()
        if action.name == "takeoff":
            self.flying, self.height = True, TAKEOFF_HEIGHT_CM
        elif action.name == "land":
            self.flying, self.height = False, 0
        elif action.name in ("up", "down") and self.height is not None:
            self.height += action.amount if action.name == "up" else -action.amount

    def _lose_link(self, frame, why: str, tried: Action | None = None) -> None:
        self.down_reason = f"link lost: {why}"
        if self.flying and (tried is None or tried.name != "land"):
            try:
                self.sink.send(Action("land"))
                self._record(frame, None, Action("land"), True, f"link lost: {why}")
            except LinkError as e:
                self._record(frame, None, Action("land"), False, f"link lost, landing failed too: {e}")
        self.flying = False
