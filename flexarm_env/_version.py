"""The one source of the version: the ``flexarm`` distribution's metadata (``pyproject.toml`` reads it from here),
``flexarm.__version__``, ``flexarm_env.__version__`` and ``flexarm --version``."""

__version__ = "0.2.0"
