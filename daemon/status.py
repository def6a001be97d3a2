"""Status, tracks and events over Zenoh; the status and command queryables; the `uav-survey status` view.

Keys (DESIGN.md "Zenoh"): ``uav/<id>/status`` (>= 1 Hz and on change, also a
queryable answering the latest status), ``uav/<id>/tracks``,
``uav/<id>/events`` (one JSON object per decision, replan, warning, error or
state change), ``uav/<id>/command`` (queryable: ``{"command": ...}`` ->
``{"ok": bool, "error": str}``).

Zenoh calls the queryables on its own threads.  The status queryable answers
from the last encoded status (no loop round trip); the command queryable
hands the command to the event loop with ``run_coroutine_threadsafe`` and
waits (bounded) for its answer on the Zenoh thread.  Events are published
from a thread of their own (the event pump, a bounded queue that drops its
oldest): their publisher blocks under congestion, and the event loop must not.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import sys
import threading
import time
from typing import Any, Awaitable, Callable

from autonomy.coverage import finite_or_null

log = logging.getLogger(__name__)

SCHEMA = 1
COMMANDS = ("start", "pause", "resume", "return", "replan")
STATES = ("connecting", "planning", "ready", "flying", "paused", "returning", "complete", "link_lost", "stopped")
EVENT_KINDS = ("decision", "replan", "warning", "error", "state", "info", "command")
COMMAND_TIMEOUT_S = 10.0
# A command is a few dozen bytes: a larger query is refused before it is decoded (a ground link
# that sent megabytes gets a short answer, and Zenoh's thread does not spend a second decoding).
COMMAND_MAX_BYTES = 65536
COMMAND_ECHO_CHARS = 40  # an unknown command is quoted this far in the reply
# Events wait here for the network (their publisher blocks under congestion, on its own thread);
# beyond this many the oldest is dropped and counted.  The stop gives the last ones this long.
EVENT_QUEUE = 256
EVENT_DRAIN_S = 1.0

STATUS_KEYS = ("schema", "stamp", "vehicle_id", "state", "position", "mission", "coverage_fraction", "tracks",
               "last_decision", "link")


def keys(vehicle_id: str) -> dict[str, str]:
    return {k: f"uav/{vehicle_id}/{k}" for k in ("status", "tracks", "events", "command", "detections")}


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def status_message(*, vehicle_id: str, state: str, lat: float, lon: float, alt_m: float, current: int, total: int,
                   milestones_done: int, milestones_total: int, coverage_fraction: float, tracks: int,
                   last_decision: dict | None, autopilot: bool, sensors: bool, extra: dict | None = None,
                   stamp: float | None = None) -> dict:
    """The ``uav/<id>/status`` payload (contract fields; ``extra`` adds new keys only)."""
    msg = {
        "schema": SCHEMA,
        "stamp": time.time() if stamp is None else stamp,
        "vehicle_id": vehicle_id,
        "state": state,
        "position": {"lat": _finite(lat), "lon": _finite(lon), "alt_m": _finite(alt_m)},
        "mission": {"current": int(current), "total": int(total), "milestones_done": int(milestones_done),
                    "milestones_total": int(milestones_total)},
        "coverage_fraction": float(coverage_fraction),
        "tracks": int(tracks),
        "last_decision": last_decision or {"action": None, "reason": None, "stamp": None},
        "link": {"autopilot": bool(autopilot), "sensors": bool(sensors)},
    }
    for k, v in (extra or {}).items():
        msg.setdefault(k, v)
    return msg


def event_message(vehicle_id: str, kind: str, message: str, **fields) -> dict:
    """One ``uav/<id>/events`` payload: ``{"schema", "stamp", "vehicle_id", "kind", "message", ...}``."""
    if kind not in EVENT_KINDS:
        raise ValueError(f"unknown event kind {kind!r}")
    out = {"schema": SCHEMA, "stamp": time.time(), "vehicle_id": vehicle_id, "kind": kind, "message": message}
    out.update(fields)
    return out


def validate_status(msg: dict) -> list[str]:
    """Problems of a status payload against the contract (empty list: it conforms). For tests and tools."""
    bad = [f"missing {k}" for k in STATUS_KEYS if k not in msg]
    if bad:
        return bad
    if msg["schema"] != SCHEMA:
        bad.append("schema")
    if msg["state"] not in STATES:
        bad.append(f"state {msg['state']!r}")
    if set(msg["position"]) != {"lat", "lon", "alt_m"}:
        bad.append("position keys")
    if not {"current", "total", "milestones_done", "milestones_total"} <= set(msg["mission"]):
        bad.append("mission keys")
    if not 0.0 <= msg["coverage_fraction"] <= 1.0:
        bad.append("coverage_fraction range")
    if not {"action", "reason", "stamp"} <= set(msg["last_decision"]):
        bad.append("last_decision keys")
    if set(msg["link"]) != {"autopilot", "sensors"}:
        bad.append("link keys")
    if not isinstance(msg["tracks"], int):
        bad.append("tracks not an int")
    return bad


def validate_event(msg: dict) -> list[str]:
    bad = [f"missing {k}" for k in ("schema", "stamp", "vehicle_id", "kind", "message") if k not in msg]
    if not bad and msg["kind"] not in EVENT_KINDS:
        bad.append(f"kind {msg['kind']!r}")
    return bad


def parse_command(raw: bytes) -> tuple[str | None, str]:
    """(command, "") from a command query's payload, or (None, one-line reason) for anything that is
    not a JSON object {"command": one of COMMANDS} of at most COMMAND_MAX_BYTES: never raises
    (invalid UTF-8, nesting deeper than the decoder's recursion limit, a huge number)."""
    if len(raw) > COMMAND_MAX_BYTES:
        return None, f"command message of {len(raw)} bytes; at most {COMMAND_MAX_BYTES}"
    try:
        req = json.loads(raw or b"null")
    except (ValueError, UnicodeDecodeError, RecursionError):  # int-digit limits are ValueErrors too
        req = None
    if not isinstance(req, dict):
        return None, 'expected a JSON object {"command": ...}'
    cmd = req.get("command")
    if cmd not in COMMANDS:
        shown = repr(cmd)
        if len(shown) > COMMAND_ECHO_CHARS:
            shown = shown[:COMMAND_ECHO_CHARS] + f"... ({len(shown)} characters)"
        return None, f"unknown command {shown}; expected one of {', '.join(COMMANDS)}"
    return cmd, ""


def _dumps(obj: Any) -> bytes:
    # A stray inf or nan in an event's fields goes out as null: with allow_nan=False alone it
    # raised in the tick that published the event.
    return json.dumps(finite_or_null(obj), separators=(",", ":"), allow_nan=False).encode()


class StatusBus:
    """The daemon's Zenoh side on one shared session: publishers and the two queryables.

    ``on_command(name) -> awaitable (ok, error)`` runs on the event loop.
    """

    def __init__(self, session, vehicle_id: str, on_command: Callable[[str], Awaitable[tuple[bool, str]]]):
        self.session = session
        self.vehicle_id = vehicle_id
        self.keys = keys(vehicle_id)
        self.on_command = on_command
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list = []
        self._last_status = _dumps({})
        self.published = {"status": 0, "tracks": 0, "events": 0}
        self.dropped = {"events": 0}  # events lost to a full EVENT_QUEUE (a network stalled that long)
        self.commands_answered = 0
        self._events: collections.deque = collections.deque()
        self._events_cond = threading.Condition()
        self._events_closing = False
        self._event_pump: threading.Thread | None = None

    def __enter__(self) -> "StatusBus":
        import zenoh

        self._loop = asyncio.get_running_loop()
        enc = zenoh.Encoding.APPLICATION_JSON
        cc = zenoh.CongestionControl.DROP
        self._pub = {k: self.session.declare_publisher(self.keys[k], encoding=enc, congestion_control=cc)
                     for k in ("status", "tracks")}
        # Events are rare and matter: blocked rather than dropped under congestion -- on the event
        # pump's thread: a put that blocks (a slow or lost ground link: up to Zenoh's
        # wait_before_close, seconds) must never hold the event loop, which flies the aircraft.
        self._pub["events"] = self.session.declare_publisher(self.keys["events"], encoding=enc,
                                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self._events_closing = False
        self._event_pump = threading.Thread(target=self._pump_events, name="event-pump", daemon=True)
        self._event_pump.start()
        self._entities = list(self._pub.values())
        self._entities.append(self.session.declare_queryable(self.keys["status"], self._on_status_query))
        self._entities.append(self.session.declare_queryable(self.keys["command"], self._on_command_query))
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pump, self._event_pump = self._event_pump, None
        if pump is not None:
            with self._events_cond:
                self._events_closing = True
                self._events_cond.notify()
            pump.join(EVENT_DRAIN_S)  # the last events (the stop's own) get out if the network lets them
            if pump.is_alive():
                log.warning("zenoh: %d events not sent within %.1f s of the stop (the publisher is blocked)",
                            len(self._events), EVENT_DRAIN_S)
        for e in self._entities:
            try:
                e.undeclare()
            except Exception as err:  # noqa: BLE001
                log.debug("undeclare: %s", err)
        self._entities = []

    def _put(self, which: str, payload: bytes) -> None:
        try:
            self._pub[which].put(payload)
            self.published[which] += 1
        except Exception as e:  # noqa: BLE001 - a lost status is replaced by the next one
            log.debug("zenoh put %s: %s", which, e)

    def publish_status(self, msg: dict) -> None:
        self._last_status = _dumps(msg)
        self._put("status", self._last_status)

    def publish_tracks(self, payload: bytes) -> None:
        self._put("tracks", payload)

    def wanted(self, which: str) -> bool:
        """Whether any subscriber matches ``uav/<id>/<which>`` now (about 2 us to ask): a payload that
        costs to encode (the tracks) is skipped while nobody listens.  True when Zenoh cannot say."""
        try:
            return bool(self._pub[which].matching_status.matching)
        except Exception:  # noqa: BLE001 - unknown: publish
            return True

    def publish_event(self, msg: dict) -> None:
        """Queue ``msg`` for the event pump (never blocks: a full queue drops its oldest, counted)."""
        payload = _dumps(msg)
        with self._events_cond:
            if len(self._events) >= EVENT_QUEUE:
                self._events.popleft()
                self.dropped["events"] += 1
            self._events.append(payload)
            self._events_cond.notify()

    def _pump_events(self) -> None:
        """The event publisher's thread: the queue in order, until closed and drained."""
        while True:
            with self._events_cond:
                while not self._events and not self._events_closing:
                    self._events_cond.wait()
                if not self._events:
                    return
                payload = self._events.popleft()
            self._put("events", payload)

    # -- Zenoh threads ----------------------------------------------------------

    def _on_status_query(self, query) -> None:
        try:
            query.reply(self.keys["status"], self._last_status)
        except Exception as e:  # noqa: BLE001
            log.debug("status query: %s", e)

    def _on_command_query(self, query) -> None:
        try:
            ok, err = False, ""
            raw = query.payload.to_bytes() if query.payload is not None else b""
            cmd, err = parse_command(raw)
            if cmd is not None and (self._loop is None or self._loop.is_closed()):
                err = "daemon is shutting down"
            elif cmd is not None:
                fut = asyncio.run_coroutine_threadsafe(self.on_command(cmd), self._loop)
                try:
                    ok, err = fut.result(timeout=COMMAND_TIMEOUT_S)
                except TimeoutError:
                    fut.cancel()
                    ok, err = False, f"{cmd}: no result within {COMMAND_TIMEOUT_S:g} s"
                except Exception as e:  # noqa: BLE001
                    ok, err = False, f"{cmd}: {type(e).__name__}: {e}"
            query.reply(self.keys["command"], _dumps({"ok": bool(ok), "error": err or ""}))
            self.commands_answered += 1
        except Exception as e:  # noqa: BLE001 - never raise into Zenoh
            log.warning("command query: %s", e)


def no_peer_text(endpoint: str | None) -> str:
    """What the client side says when its Zenoh session reaches nobody."""
    return "no Zenoh peer or router reached" + (f" at {endpoint}" if endpoint else "")


def send_command(session, vehicle_id: str, command: str, timeout_s: float = 10.0, endpoint: str | None = None) -> dict:
    """Client side (blocking): ask ``uav/<id>/command`` and return its reply ``{"ok", "error"}``; with
    no reply and no Zenoh peer reached the error says so (``endpoint``: where it was looked for)."""
    replies = session.get(keys(vehicle_id)["command"], payload=_dumps({"command": command}), timeout=timeout_s)
    malformed = False
    for r in replies:
        if r.ok is not None:
            try:
                v = json.loads(r.ok.payload.to_bytes())
            except ValueError:
                v = None
            if isinstance(v, dict) and isinstance(v.get("ok"), bool):
                return v
            malformed = True
    if malformed:
        return {"ok": False, "error": 'a malformed reply (not {"ok", "error"})'}
    return {"ok": False, "error": "no reply" + (f": {no_peer_text(endpoint)}" if peer_count(session) == 0 else "")}


def query_status(session, vehicle_id: str, timeout_s: float = 5.0) -> dict | None:
    """The status ``uav/<id>/status`` answers (a JSON object), or None: no answer, or none that is one."""
    for r in session.get(keys(vehicle_id)["status"], timeout=timeout_s):
        if r.ok is not None:
            try:
                v = json.loads(r.ok.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(v, dict):
                return v
    return None


# -- `uav-survey status` ----------------------------------------------------------


# The daemon publishes its status at 1 Hz or faster: this long without one, the view says that what
# it shows is old (the daemon stopped, or the ground link is down), not only that it waits.
STATUS_STALE_S = 3.0


def _connection_line(peers: int | None, endpoint: str | None) -> str:
    at = f" at {endpoint}" if endpoint else ""
    if peers is None:
        return ""
    if peers == 0:
        return f"[bold red]{_text(no_peer_text(endpoint))}[/] (is the daemon's Zenoh listening there?)"
    return f"Zenoh: connected{_text(at)} ({peers} peer{'s' if peers != 1 else ''} or router{'s' if peers != 1 else ''})"


def _dict(v) -> dict:
    return v if isinstance(v, dict) else {}


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fmt(v, spec: str, none: str = "-") -> str:
    """A number from a message formatted with ``spec``; "-" when absent, "?" when not a number."""
    if v is None:
        return none
    return format(v, spec) if _number(v) else "?"


def _text(v) -> str:
    """Foreign text shown as it is (rich markup in it escaped)."""
    from rich.markup import escape

    return escape(str(v))


def _render(status: dict | None, events: list[dict], tracks: dict | None, *, vehicle_id: str = "<id>",
            status_age_s: float | None = None, peers: int | None = None, endpoint: str | None = None,
            dropped: int = 0):
    """The live view: ``status_age_s`` [s] since the last status arrived (None: not known),
    ``peers`` the Zenoh peers and routers the session reaches (None: not known), ``dropped`` the
    messages on the vehicle's keys that were not JSON objects.  Never raises on what a message holds."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table

    conn = _connection_line(peers, endpoint)
    if status is None:
        text = f"waiting for uav/{_text(vehicle_id)}/status ..."
        return Panel(text + ("\n" + conn if conn else ""), title="uav-survey status")
    t = Table.grid(padding=(0, 2))
    t.add_column(style="bold")
    t.add_column()
    if status_age_s is not None and status_age_s > STATUS_STALE_S:
        t.add_row("[bold red]STALE[/]", f"[bold red]no status for {status_age_s:.0f} s: everything below is as "
                  "it was then[/] (the daemon stopped, or the link to it is down)")
    if conn and (peers == 0 or (status_age_s is not None and status_age_s > STATUS_STALE_S)):
        t.add_row("link here", conn)
    # Everything below comes off the network: a field of the wrong type shows as "?" and foreign
    # text is escaped (a "[/]" in a reason would be rich markup, and raise), never a traceback.
    p, m, link = _dict(status.get("position")), _dict(status.get("mission")), _dict(status.get("link"))
    fmt = _fmt
    t.add_row("vehicle", f"{_text(status.get('vehicle_id'))}   state [bold]{_text(status.get('state'))}[/]   "
              f"mode {_text(status.get('mode', '-'))}")
    t.add_row("position", f"{fmt(p.get('lat'), '.6f')}, {fmt(p.get('lon'), '.6f')}, {fmt(p.get('alt_m'), '.1f')} m")
    unverified = "   [bold red]UNVERIFIED on the vehicle (an interrupted change)[/]" \
        if status.get("mission_verified") is False else ""
    t.add_row("mission", f"item {_text(m.get('current'))}/{_text(m.get('total'))}   milestones "
              f"{_text(m.get('milestones_done'))}/{_text(m.get('milestones_total'))}{unverified}")
    cov = status.get("coverage_fraction", 0)
    t.add_row("coverage", f"{fmt(100 * cov if _number(cov) else None, '.1f', '?')} %")
    w = status.get("wind")
    t.add_row("wind", "[bold]none from the autopilot: predicting in still air[/]" if not isinstance(w, dict) else
              f"from {fmt(w.get('from_deg'), '.0f')} deg at {fmt(w.get('speed_mps'), '.1f')} m/s "
              f"({fmt(w.get('age_s'), '.0f')} s old)")
    t.add_row("links", f"autopilot {'up' if link.get('autopilot') is True else 'DOWN'}   "
              f"sensors {'up' if link.get('sensors') is True else 'DOWN'}")
    errors = status.get("tick_errors")
    if isinstance(errors, int) and errors > 0:
        t.add_row("autonomy", f"[bold red]{errors} failed steps[/] (see the error events; 3 in a row apply the "
                  "daemon_loss failsafe)")
    lost = status.get("events_dropped")
    if isinstance(lost, int) and lost > 0:
        t.add_row("events", f"[bold]{lost} dropped[/] (the ground link stalled: the event log here is incomplete)")
    if dropped:
        t.add_row("dropped here", f"[bold]{dropped} malformed messages[/] (not JSON objects) on this vehicle's keys")
    ld = _dict(status.get("last_decision"))
    t.add_row("last decision", f"{_text(ld.get('action'))}: {_text(ld.get('reason'))}")
    tr = Table(title=f"tracks ({_text(status.get('tracks', 0))})", expand=True)
    for c in ("id", "kind", "lat", "lon", "alt_m", "radius_m"):
        tr.add_column(c)
    rows = _dict(tracks).get("tracks")
    for x in [x for x in rows if isinstance(x, dict)][:10] if isinstance(rows, list) else ():
        tr.add_row(_text(x.get("id")), _text(x.get("kind")), fmt(x.get("lat"), ".6f"), fmt(x.get("lon"), ".6f"),
                   fmt(x.get("alt_m"), ".1f"), fmt(x.get("radius_m"), ".1f"))
    ev = Table(title="last events", expand=True)
    ev.add_column("kind")
    ev.add_column("message")
    for e in [e for e in events if isinstance(e, dict)][-8:]:
        ev.add_row(_text(e.get("kind")), _text(str(e.get("message"))[:120]))
    return Group(Panel(t, title="uav-survey status"), tr, ev)


def peer_count(session) -> int | None:
    """Zenoh peers and routers the session is connected to (None if the session cannot say)."""
    try:
        return len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
    except Exception:  # noqa: BLE001 - informational only: the view goes on without it
        return None


def run_status_view(vehicle_id: str, endpoint: str, once: bool = False, duration_s: float | None = None) -> int:
    """Follow a vehicle live (rich); ``once`` prints the queried status as JSON and returns."""
    import threading

    import zenoh
    from rich.live import Live

    from sensors.zenoh_config import ZenohSettings, to_zenoh_config

    session = zenoh.open(to_zenoh_config(ZenohSettings.connecting_to(endpoint)))
    try:
        if once:
            st = query_status(session, vehicle_id)
            if st is not None:
                print(json.dumps(st, indent=2))
                return 0
            why = f"; {no_peer_text(endpoint)}" if peer_count(session) == 0 else ""
            print(f"uav-survey: status: no answer from uav/{vehicle_id}/status{why}", file=sys.stderr)
            return 1
        lock = threading.Lock()
        state: dict[str, Any] = {"status": None, "tracks": None, "events": [], "dropped": 0}
        k = keys(vehicle_id)

        def on(which):
            def cb(sample):
                try:
                    v = json.loads(sample.payload.to_bytes())
                except ValueError:
                    v = None
                with lock:
                    if not isinstance(v, dict):  # not JSON, or JSON but no object: counted, shown, dropped
                        state["dropped"] += 1
                        return
                    if which == "events":
                        state["events"] = (state["events"] + [v])[-50:]
                    else:
                        state[which] = v
                        if which == "status":
                            state["status_mono"] = time.monotonic()
            return cb

        subs = [session.declare_subscriber(k[w], on(w)) for w in ("status", "tracks", "events")]
        first = query_status(session, vehicle_id, timeout_s=2.0)
        with lock:
            if state["status"] is None and isinstance(first, dict):
                state["status"], state["status_mono"] = first, time.monotonic()
        t_end = None if duration_s is None else time.monotonic() + duration_s

        def view():
            peers = peer_count(session)
            with lock:
                st, since = state["status"], state.get("status_mono")
                age = None if since is None else time.monotonic() - since
                return _render(st, list(state["events"]), state["tracks"], vehicle_id=vehicle_id,
                               status_age_s=age, peers=peers, endpoint=endpoint, dropped=state["dropped"])

        with Live(view(), refresh_per_second=4) as live:
            try:
                while t_end is None or time.monotonic() < t_end:
                    time.sleep(0.25)
                    live.update(view())
            except KeyboardInterrupt:
                pass
        for s in subs:
            s.undeclare()
        return 0
    finally:
        session.close()
