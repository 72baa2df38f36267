"""piezowatch: condition monitoring of piezoelectric actuators from their drive current.

The repository root is this package; ``ingest``, ``models``, ``rules``,
``monitor`` and ``deploy`` are its subpackages, in the order the data flows:
frame -> validated block -> window features -> estimates -> rule states ->
alerts -> deliveries.
"""

__version__ = "0.1.0"
