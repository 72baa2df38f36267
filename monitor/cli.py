"""The ``piezowatch`` command: run, forensics, record, calibrate, check-config, simulate, demo
(docs/contract.md, "Command line").

Subcommands are imported when used, so ``piezowatch forensics`` does not pay
for zenoh and a broken optional part does not take the whole CLI down. Exit
statuses are those of :mod:`piezowatch.monitor.exit_codes`.
"""

from __future__ import annotations

import importlib
import sys

import click

from piezowatch.monitor import exit_codes

COMMANDS = {
    "run": ("piezowatch.monitor.run_cli", "run_cmd", "Run the live monitor (zenoh in, state, alerts and webhooks out)."),
    "forensics": ("piezowatch.monitor.forensics_cli", "forensics_cmd", "Analyse MCAP recordings offline into report.json and report.html."),
    "record": ("piezowatch.monitor.record_cli", "record_cmd", "Record zenoh traffic into rotating MCAP files."),
    "calibrate": ("piezowatch.monitor.calibrate", "calibrate_cmd", "Fit each actuator's models from recordings with a displacement channel (--params)."),
    "check-config": ("piezowatch.monitor.check_config", "check_config_cmd", "Validate a configuration file and print the effective settings."),
    "simulate": ("piezowatch.models.sim.cli", "simulate_cmd", "Simulate actuators (docs/physics.md) to MCAP or live over zenoh."),
    "demo": ("piezowatch.monitor.demo", "demo_cmd", "Monitor plus a simulated fleet on loopback, with a live table."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr, _ = COMMANDS[name]
        command = getattr(importlib.import_module(module), attr)
        if command.epilog is None:
            command.epilog = exit_codes.EPILOG
        return command

    def format_commands(self, ctx, formatter):
        with formatter.section("Commands"):
            formatter.write_dl([(name, help_) for name, (_, _, help_) in COMMANDS.items()])

    def main(self, *args, **kwargs):
        """As click's, but a usage error exits 64, not click's 2: 2 is forensics' "nothing read"."""
        try:
            return super().main(*args, standalone_mode=False, **kwargs)
        except click.UsageError as err:
            err.show()
            sys.exit(exit_codes.USAGE)
        except click.ClickException as err:
            err.show()
            sys.exit(err.exit_code)
        except click.exceptions.Exit as err:
            sys.exit(err.exit_code)
        except click.Abort:
            click.echo("Aborted!", err=True)
            sys.exit(exit_codes.FAILED)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]}, epilog=exit_codes.EPILOG)
@click.version_option(package_name="piezowatch")
def main():
    """piezowatch: condition monitoring of piezoelectric actuators from their drive current."""


if __name__ == "__main__":
    main()
