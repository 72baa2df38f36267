"""Exit statuses of the ``piezowatch`` command (docs/contract.md, "Exit statuses").

The forensics statuses 2 and 3 are the contract's; usage, output and configuration errors
take the BSD ``sysexits.h`` codes, so a service manager or a script tells them apart.
"""

OK = 0
FAILED = 1          # the monitor could not start, or stopped on an error
NOTHING_READ = 2    # forensics: no input could be read at all
PARTIAL = 3         # forensics: some input was cut short or unreadable in part
USAGE = 64          # EX_USAGE: an unknown option, a missing argument
CANT_CREATE = 73    # EX_CANTCREAT: forensics' output folder cannot be created or written
CONFIG = 78         # EX_CONFIG: the configuration cannot be read or is invalid

EPILOG = ("Exit status: 0 success; 1 could not start or failed (forensics: the --scheduler cannot be reached); 2 forensics read no input; "
          "3 forensics read some input only in part; 64 usage error; 73 the output folder "
          "cannot be written; 78 configuration error.")
