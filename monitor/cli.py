"""The ``piezowatch`` command: run, forensics, simulate, demo (CONTRACT section 8).

Subcommands are imported when used, so ``piezowatch forensics`` does not pay
for zenoh and a broken optional part does not take the whole CLI down.
"""

from __future__ import annotations

import importlib

import click

COMMANDS = {
    "run": ("piezowatch.monitor.service", "run_cmd", "Run the live monitor (zenoh in, state, alerts and webhooks out)."),
    "forensics": ("piezowatch.monitor.forensics", "forensics_cmd", "Analyse MCAP recordings offline into report.json and report.html."),
    "simulate": ("piezowatch.models.sim.cli", "simulate_cmd", "Simulate actuators (physics per DOMAIN.md) to MCAP or live over zenoh."),
    "demo": ("piezowatch.monitor.demo", "demo_cmd", "Monitor plus a simulated fleet on loopback, with a live table."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr, _ = COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx, formatter):
        with formatter.section("Commands"):
            formatter.write_dl([(name, help_) for name, (_, _, help_) in COMMANDS.items()])


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="piezowatch")
def main():
    """piezowatch: condition monitoring of piezoelectric actuators from their drive current."""


if __name__ == "__main__":
    main()
