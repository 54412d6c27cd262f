"""``hippoloc autopilot setup``: read the autopilot's parameters, show what must change for it to
fuse hippoloc's positions (drivers/autopilot_params.py: ArduSub's VISO_TYPE, EK3_SRC1_*,
GPS1_TYPE, EK3_POSNE_M_NSE; PX4's EKF2_*), set them on request, read them back and say when a
reboot is needed."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import HippolocError

AUTOPILOTS = {"ardusub": "ardupilot", "px4": "px4"}


@dataclass
class ParamRow:
    name: str
    current: float | None
    wanted: float
    why: str
    reboot: bool
    essential: bool

    @property
    def ok(self) -> bool:
        return self.current is not None and abs(self.current - self.wanted) < 1e-6


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:g}"


def setup(link, autopilot: str, route: str, apply: bool, reboot: bool, log,
          velocity: bool = False) -> list[ParamRow]:
    """Read, compare and (with ``apply``) set the parameters ``route`` needs (with ``velocity``:
    and those that make the EKF fuse the velocity sent); returns the rows as read back.
    ``link``: a MavlinkLink whose autopilot has answered."""
    from ..drivers.autopilot_params import requirements

    family = AUTOPILOTS[autopilot]
    if link.autopilot != family:
        raise HippolocError(f"--autopilot {autopilot}: the autopilot on {link.url} says it is "
                            f"{link.autopilot}")
    try:
        reqs = requirements(family, route, velocity)
    except ValueError as exc:
        raise HippolocError(str(exc)) from None
    rows = []
    for r in reqs:
        current = link.get_param(r.name)
        if current is None:
            raise HippolocError(f"{r.name}: the autopilot has no such parameter (an older firmware? "
                                f"FACTS.md lists the names measured)")
        rows.append(ParamRow(r.name, current, float(r.value), r.why, r.reboot, r.essential))
    width = max(len(r.name) for r in rows)
    for row in rows:
        state = "ok" if row.ok else f"{_fmt(row.current)} -> {_fmt(row.wanted)}"
        tag = " (after a reboot)" if row.reboot and not row.ok else ""
        log(f"{row.name:<{width}}  {state:<12} {row.why}{tag}")
    todo = [row for row in rows if not row.ok]
    if not todo:
        log(f"the autopilot takes hippoloc's positions by {route}: nothing to change")
        return rows
    if not apply:
        log(f"dry run: {len(todo)} parameter(s) would change; nothing was set")
        return rows
    for row in todo:
        got = link.set_param(row.name, row.wanted)
        if got is None or abs(got - row.wanted) > 1e-6:
            raise HippolocError(f"{row.name}: set to {_fmt(row.wanted)}, but the autopilot reports "
                                f"{_fmt(got)}")
    for row in rows:                                   # read everything back
        row.current = link.get_param(row.name)
        if not row.ok:
            raise HippolocError(f"{row.name}: reads back {_fmt(row.current)}, not {_fmt(row.wanted)}")
    log(f"set {', '.join(r.name for r in todo)}; read back: all as wanted")
    pending = [r.name for r in todo if r.reboot]
    if pending and reboot:
        if not link.reboot():
            raise HippolocError("the autopilot did not accept the reboot command; power-cycle it")
        log(f"rebooted the autopilot: {', '.join(pending)} now in effect")
    elif pending:
        log(f"reboot the autopilot (or run again with --reboot): {', '.join(pending)} take(s) "
            "effect only then")
    return rows
