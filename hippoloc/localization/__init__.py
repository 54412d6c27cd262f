"""The localization pipeline: sources of measurements (recorded or live), the Localizer that
fuses them in time order, and the runs that assemble them (replay, live)."""
