"""dppipe: egocentric human-hand videos to a dexterous robot-hand point policy."""

from dppipe.runtime import set_defaults as _set_defaults

__version__ = "0.1.0"

# The environment defaults (offscreen EGL rendering, offline model hubs, quiet LiteRT) hold for any process
# that uses dppipe, not only the CLI: a script calling `dppipe.demo.run_demo` or a stage directly renders
# without a display too, and its worker processes inherit them. A variable the user set is left alone.
_set_defaults()
