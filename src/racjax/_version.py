"""The version of racjax (read by pyproject.toml and racjax.__version__)."""

__version__ = "0.1.0"
