"""The aircraft model the simulator flies: ArduPlane's guidance and a point-mass airframe.

The model itself lives in :mod:`autonomy.flight`, because the autonomy uses it
too, to predict the track the autopilot will actually fly; this module keeps
the simulator's import path.
"""

from autonomy.flight import *  # noqa: F401,F403
from autonomy.flight import __all__  # noqa: F401
