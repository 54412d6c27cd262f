"""``hippoloc burst``."""

from __future__ import annotations


from ..errors import HippolocError
from ..commandline import EXAMPLES, RECOMMENDED_BURST_S, RECOMMENDED_BURST_SEED, in_range


def add_burst_parser(sub, fmt) -> None:
    bu = sub.add_parser("burst", help="autocorrelation width and sidelobes of the burst designs",
                        description="Report the autocorrelation main-lobe width (as time and as path "
                                    "length), peak sidelobe and bandwidth of each burst design, the "
                                    "figures that decide whether a surface echo can be told from the "
                                    "direct path (docs/acoustic.md).",
                        epilog=EXAMPLES["burst"], formatter_class=fmt)
    bu.add_argument("--design", choices=("thesis", "wideband"), help="one design (default: both)")
    bu.add_argument("--fs", type=float, default=117e3, help="sample rate in Hz (default 117000)")
    # the defaults are the recommended design (docs/acoustic.md, the example tank): wide-band,
    # 30 ms in a 75 ms slot, seed 7
    bu.add_argument("--duration", type=float, default=RECOMMENDED_BURST_S,
                    help=f"burst length in s (default {RECOMMENDED_BURST_S:g}, the recommended design's)")
    bu.add_argument("--seed", type=int, default=RECOMMENDED_BURST_SEED,
                    help=f"burst seed (default {RECOMMENDED_BURST_SEED}, the example tank's)")
    bu.add_argument("--sound-speed", type=float, default=1482.0, help="m/s, for the path length (default 1482)")
    bu.add_argument("--write", metavar="WAV", help="write the burst (one --design, default wideband) as a "
                         "32-bit float WAV for programming beacons; give it back as "
                         "acoustic.schedule.burst_file")
    bu.set_defaults(func=_burst)


COMMANDS = {"burst": add_burst_parser}


def _burst(args) -> int:
    from ..acoustic.bursts import DESIGNS, autocorrelation_stats, make_burst

    # a beacon burst: sampled from audio rates to an SDR's, a tenth of a millisecond to 10 s,
    # and at least 16 samples (1e-320 s or Hz made an FFT of no points: a traceback)
    in_range(args.fs, "--fs", 1e3, 10e6, "Hz")
    in_range(args.duration, "--duration", 1e-4, 10.0, "s")
    if args.fs * args.duration < 16:
        raise HippolocError(f"--duration {args.duration:g} s at --fs {args.fs:g} Hz is {args.fs * args.duration:.1f} "
                            "samples: a burst needs at least 16")
    # between air's (about 330 m/s cold) and sea water's (about 1560 m/s): the path lengths
    in_range(args.sound_speed, "--sound-speed", 300.0, 1700.0, "m/s")
    if args.write:
        from pathlib import Path

        from ..acoustic.bursts import write_burst_file

        out = Path(args.write)
        if out.is_dir():
            raise HippolocError("--write: is a directory, give a file name", out)
        if out.suffix.lower() != ".wav":
            raise HippolocError("--write: the burst is written as WAV; give a name ending in .wav", out)
        design = args.design or "wideband"
        write_burst_file(out, make_burst(design, args.fs, args.duration, args.seed), args.fs)
        print(f"wrote {out}: {design} burst, {args.duration * 1e3:g} ms at {args.fs:g} Hz, seed {args.seed}")
        return 0
    print(f"bursts of {args.duration * 1e3:g} ms at {args.fs / 1e3:g} kHz (path lengths at {args.sound_speed:g} m/s)")
    print(f"{'design':<9} {'main lobe':>10} {'as path':>9} {'sidelobe':>9} {'RMS bandwidth':>14}")
    for d in ([args.design] if args.design else DESIGNS):
        st = autocorrelation_stats(make_burst(d, args.fs, args.duration, args.seed), args.fs)
        print(f"{d:<9} {st.mainlobe_s * 1e3:8.3f} ms {st.mainlobe_s * args.sound_speed:7.3f} m "
              f"{st.sidelobe_db:6.1f} dB {st.bandwidth_hz / 1e3:11.2f} kHz")
    return 0
