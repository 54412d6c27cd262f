"""``hippoloc doctor``: one line per part the configuration needs, OK or what is wrong and how to
fix it; exit 0 only when every needed part is OK (docs/raspberry-pi.md).

Parts: the RTL-SDR library, the dongle (present, not held by the kernel's DVB driver), its tuner
and gain table and the configured centre and rate; PortAudio and the configured input (rate,
channels); the gantry's CAN bus; the autopilot (reachable, its kind, whether its parameters take
hippoloc's positions); free disk for recordings; CPU headroom (the extraction of the configured
streams, measured here, in cores). The machine is asked through ``probes``
(hippoloc.drivers.probe.MachineProbes; tests give fakes).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HippolocError

MIN_RECORDING_H = 1.0          # free disk for at least this much recording, else FAIL
CPU_SHARE_MAX = 0.5            # the measured streams may need at most this share of the cores


@dataclass
class Finding:
    part: str
    state: str                 # "OK", "FAIL" or "skip"
    text: str

    def line(self) -> str:
        return f"{self.state:<5} {self.part}: {self.text}"


def _check(part: str, fn) -> Finding:
    """Run one check: its text when fine, the HippolocError's when not."""
    try:
        return Finding(part, "OK", fn())
    except HippolocError as exc:
        return Finding(part, "FAIL", str(exc))


def examine(tank, probes, mavlink: str | None = None, gantry: str | None = None,
            record_dir: Path | None = None, wait_s: float = 5.0, signing_key=None,
            autopilot_route: str = "vision", cpu_seconds: float = 1.0,
            allow_unsigned: bool = False) -> list[Finding]:
    out: list[Finding] = []
    if tank is None or tank.em is None:
        out.append(Finding("rtl-sdr", "skip", "no [em] in the configuration"))
    else:
        out += _rtlsdr(tank.em, probes)
    if tank is None or tank.acoustic is None:
        out.append(Finding("audio", "skip", "no [acoustic] in the configuration"))
    else:
        out.append(_check("portaudio", probes.portaudio))
        if out[-1].state == "OK":
            rx = tank.acoustic.receiver
            out.append(_check("audio input", lambda: probes.audio_input(rx)
                              + f": {rx.sample_rate_hz:g} Hz x {rx.channels} accepted"))
    if tank is not None and tank.gantry is not None:
        if gantry:
            out.append(_check("can gantry", lambda: probes.can_bus(tank.gantry.interface, gantry)
                              or f"{tank.gantry.interface} channel {gantry} opens"))
        else:
            out.append(Finding("can gantry", "skip", "give --gantry CHANNEL to check the bus"))
    if mavlink:
        out.append(_check("autopilot", lambda: _autopilot(probes, mavlink, wait_s, signing_key, autopilot_route,
                                                          allow_unsigned)))
    else:
        out.append(Finding("autopilot", "skip", "give --mavlink URL to check it"))
    if tank is not None:
        out.append(_check("disk", lambda: _disk(tank, probes, record_dir or Path.cwd())))
        out.append(_check("cpu", lambda: _cpu(tank, cpu_seconds)))
    return out


def _rtlsdr(em, probes) -> list[Finding]:
    out = [_check("rtl-sdr library", probes.rtlsdr_library)]
    from ..drivers.probe import DVB_MODULES, RTL_SDR_USB_IDS

    dongles = [d for d in probes.usb_devices() if (d[0], d[1]) in RTL_SDR_USB_IDS]
    held = sorted(set(DVB_MODULES) & probes.kernel_modules())
    if not dongles:
        out.append(Finding("rtl-sdr dongle", "FAIL", "no RTL2832U dongle on USB (0bda:2838): plug "
                                                     "it in (a powered hub if the Pi browns out)"))
        return out
    if held:
        out.append(Finding("rtl-sdr dongle", "FAIL",
                           f"held by the kernel's DVB-T driver ({', '.join(held)}): sudo cp "
                           "deploy/blacklist-rtl-sdr.conf /etc/modprobe.d/ && sudo modprobe -r "
                           + " ".join(held)))
        return out
    vid, pid, name = dongles[0]
    out.append(Finding("rtl-sdr dongle", "OK", f"{name or 'RTL2832U'} ({vid}:{pid}), not held by the kernel"))
    if out[0].state != "OK":
        return out
    out.append(_check("rtl-sdr tuner", lambda: _tuner(em.receiver, probes)))
    return out


def _tuner(receiver, probes) -> str:
    info = probes.dongle(receiver)
    gains = info["gains_db"]
    if gains and min(abs(g - receiver.gain_db) for g in gains) > 0.6:
        near = min(gains, key=lambda g: abs(g - receiver.gain_db))
        raise HippolocError(f"{info['tuner']} has no gain step near em.receiver.gain_db "
                            f"{receiver.gain_db:g} dB (nearest {near:g}; steps {gains[0]:g}-{gains[-1]:g} dB)")
    if abs(info["sample_rate_hz"] - receiver.sample_rate_hz) > 1.0:
        raise HippolocError(f"asked for {receiver.sample_rate_hz:g} S/s, the dongle runs at "
                            f"{info['sample_rate_hz']:g}: choose a rate it supports (0.25-3.2 MS/s)")
    if abs(info["center_frequency_hz"] - receiver.center_frequency_hz) > 1000:
        raise HippolocError(f"asked for {receiver.center_frequency_hz / 1e6:.3f} MHz, the {info['tuner']} "
                            f"tuned to {info['center_frequency_hz'] / 1e6:.3f} MHz: outside its range")
    return (f"{info['tuner']}, {len(gains)} gain steps, {receiver.gain_db:g} dB available, "
            f"{receiver.center_frequency_hz / 1e6:.3f} MHz at {receiver.sample_rate_hz / 1e6:g} MS/s set and read back")


def _autopilot(probes, url, wait_s, key, route, allow_unsigned: bool = False) -> str:
    from .autopilot_setup import AUTOPILOTS
    from ..drivers.autopilot_params import requirements
    from ..drivers.mavlink_link import commanding_allowed
    from ..drivers.mavlink_url import parse_mavlink_url

    if not parse_mavlink_url(url).broadcast and not commanding_allowed(url, key is not None, allow_unsigned):
        # the check sends heartbeats and parameter requests; to another machine, unsigned, any
        # host on the path can answer as the autopilot (the rule the commands follow; a
        # broadcast is refused by the link itself, in its own words)
        raise HippolocError(f"refusing to talk unsigned MAVLink to another machine over {url!r}: give "
                            "--signing-key, or --allow-unsigned; nothing was sent")

    wanted = {ap: requirements(ap, route if not (ap == "px4" and route == "gps") else "vision")
              for ap in set(AUTOPILOTS.values())}
    names = sorted({r.name for reqs in wanted.values() for r in reqs})
    kind, values = probes.autopilot(url, wait_s, key, names)
    if kind not in wanted:
        return f"{kind} autopilot on {url} (its parameters are not checked)"
    wrong = [r for r in wanted[kind] if r.essential and (values.get(r.name) is None
                                                          or abs(values[r.name] - r.value) > 1e-6)]
    if wrong:
        name = "ardusub" if kind == "ardupilot" else "px4"
        raise HippolocError(f"{kind} on {url} does not take external positions by {route} "
                            f"({', '.join(f'{r.name} {values.get(r.name)}' for r in wrong)}): run hippoloc "
                            f"autopilot setup --autopilot {name} --route {route} --mavlink {url}")
    return f"{kind} on {url}, set up for positions by {route}"


def _disk(tank, probes, where: Path) -> str:
    rate = 0.0                                        # bytes per second of recording
    if tank.em is not None:
        rate += 2 * tank.em.receiver.sample_rate_hz   # cu8: two bytes a sample
    if tank.acoustic is not None:
        rx = tank.acoustic.receiver
        rate += 2 * rx.sample_rate_hz * rx.channels   # 16-bit WAV
    free = probes.disk_free(where)
    hours = free / rate / 3600 if rate else float("inf")
    text = f"{free / 1e9:.1f} GB free at {where}: {hours:.1f} h of recording at {rate / 1e6:.2f} MB/s"
    if hours < MIN_RECORDING_H:
        raise HippolocError(text + f" (less than {MIN_RECORDING_H:g} h): free space or --record elsewhere")
    return text


def _cpu(tank, seconds: float) -> str:
    """The configured streams' extraction, timed here on synthetic signals, in cores."""
    cost = 0.0
    parts = []
    if tank.em is not None:
        c = em_cost(tank.em, seconds)
        cost += c
        parts.append(f"EM {c:.3f}")
    if tank.acoustic is not None:
        c = acoustic_cost(tank, seconds)
        cost += c
        parts.append(f"acoustic {c:.3f}")
    cores = os.cpu_count() or 1
    text = f"the streams need {cost:.3f} core ({', '.join(parts) or 'none'}) of {cores}"
    if cost > CPU_SHARE_MAX * cores:
        raise HippolocError(text + ": too much; set em.processing.segments_per_reading = 16 or a "
                                   "lower sample rate (docs/raspberry-pi.md)")
    return text


def em_cost(em, seconds: float) -> float:
    """Core-seconds per second of RSS extraction at the configured rate and reading rate, over
    ``seconds`` of distinct synthetic blocks (one reused block would stay in the cache).
    bench/bench_pi_budget.py measures with it too."""
    from ..em.rss import RssExtractor
    from ..em.simulate import synthesize_burst
    from ..iq.blocks import IQBlock

    fs, fc = em.receiver.sample_rate_hz, em.receiver.center_frequency_hz
    ex = RssExtractor(em)
    n = ex.block_samples(fs)
    rng = np.random.default_rng(0)
    offsets = np.array([b.frequency_hz for b in em.beacons]) - fc
    levels = np.full(len(em.beacons), -40.0)
    blocks = [IQBlock(k * n / fs, fs, fc, synthesize_burst(levels, offsets, fs, n, rng, -50.0, 0.01 + 0.005j))
              for k in range(max(1, int(round(seconds * fs / n))))]
    ex.process(blocks[0])                             # compiled kernels loaded
    t = time.process_time()
    for b in blocks:
        ex.process(b)
    return (time.process_time() - t) / (len(blocks) * n / fs)


def acoustic_cost(tank, seconds: float) -> float:
    """Core-seconds per second of the TDOA chain on a short simulated recording of this tank
    (at its receiver's rate). bench/bench_pi_budget.py measures with it too."""
    import tempfile

    from ..acoustic import chain
    from ..acoustic.simulate import AcousticSimSettings, simulate_acoustic
    from ..acoustic.tdoa import TdoaSettings
    from ..dataset import load_dataset

    fs = tank.acoustic.receiver.sample_rate_hz
    with tempfile.TemporaryDirectory(prefix="hippoloc-doctor-") as tmp:
        d = simulate_acoustic(Path(tmp) / "a", AcousticSimSettings(scenario="static", sample_rate_hz=fs,
                                                                   duration_s=max(seconds, 1.0) + 1.0),
                              tank.path)
        ds = load_dataset(d)
        c = chain.sound_speed(ds)
        for _ in chain.make_extractor(ds, TdoaSettings(), c).run():
            pass                                      # compiled kernels loaded
        t = time.process_time()
        for _ in chain.make_extractor(ds, TdoaSettings(), c).run():
            pass
        return (time.process_time() - t) / ds.audio.open(0).duration_s


def report(findings: list[Finding], log=print) -> int:
    """Print the lines; 0 when nothing needed failed, else 1."""
    for f in findings:
        log(f.line())
    failed = [f for f in findings if f.state == "FAIL"]
    log(f"{len(failed)} part(s) to fix" if failed else "everything the configuration needs is OK")
    return 1 if failed else 0
