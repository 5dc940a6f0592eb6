"""Sub-commands of the ``racjax`` CLI, one module each (see :mod:`racjax.cli`)."""
