"""Probes: the one-off measurements behind docs/results/beyond_paper/, run as `./flame probe NAME …`.

Each probe is a module here with `add_arguments(parser)` and `run(args)`; PROBES names them; what several
share is in `common`. A probe's module is imported only when that probe is asked for (`./flame probe NAME`),
so the other commands neither wait for the probes' imports (matplotlib, the simulator) nor fail with them.
"""

from __future__ import annotations

import argparse
import importlib

# name -> (module under flame_bringup.probes, one line of help)
PROBES = {
    "grasp": ("grasp", "where a scoop policy closes the gripper, against the expert in the same episodes"),
    "image-reliance": ("image_reliance", "how much a run's policies look at the camera, round by round"),
    "local-round": ("local_round", "one federated round by hand: the robots' training or the averaging?"),
    "solo": ("solo", "a policy trained without federation on one robot or several pooled, then grasp-probed"),
    "localisation": ("localisation", "how many scenes the image encoder needs to find the objects a grasp needs"),
    "objects": ("objects", "how well the image encoder finds the objects relative to the gripper in unseen envs"),
    "localisation-plot": ("localisation_plot", "draws the localisation probe's tables as error against scenes"),
    "actuation": ("actuation", "a run's best round on test with ELSA's velocity clamp and gripper threshold or not"),
    "floor": ("floor", "what success a policy that knows nothing gets on a run's test episodes: untrained, constant"),
}


class _ProbeParser(argparse.ArgumentParser):
    """A probe's parser, filled in from its module the first time it parses (or prints its help)."""

    def __init__(self, *args, module: str, **kwargs):
        super().__init__(*args, formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)
        self._module = f"{__name__}.{module}"
        self._loaded = False

    def parse_known_args(self, args=None, namespace=None):
        if not self._loaded:
            self._loaded = True
            probe = importlib.import_module(self._module)
            self.description = probe.__doc__
            probe.add_arguments(self)
            self.set_defaults(func=probe.run)
        return super().parse_known_args(args, namespace)


def add_probe_parser(subparsers) -> argparse.ArgumentParser:
    """The `probe` subcommand, one sub-subcommand per probe; the parsed arguments' `func` runs it."""
    probe = subparsers.add_parser("probe", help="measurements beyond the paper (docs/results/beyond_paper/)")
    probes = probe.add_subparsers(dest="probe", required=True, metavar="NAME", parser_class=_ProbeParser)
    for name, (module, help_line) in PROBES.items():
        probes.add_parser(name, help=help_line, module=module)
    return probe


def main(argv: list[str]) -> int:
    """`./flame probe ARGV…` without the rest of the command line (the tests run the probes so)."""
    parser = argparse.ArgumentParser(prog="flame")
    add_probe_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["probe", *argv])
    return args.func(args) or 0
