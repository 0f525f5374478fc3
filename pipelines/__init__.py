"""pdx library: typed, importable steps of the ProxiDex data and training chain."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("pdx")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"
