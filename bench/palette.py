"""The colours of the recordings and the viewer's checks, in one light module (numpy only).

The recorder draws with them and the viewer looks for them on screen, so both read them here;
importing them costs neither rerun nor pyarrow (issue 23, "light contracts"). The report's
per-policy colours are figure styling and live with the figures (``bench.report.spec``).
"""

from __future__ import annotations

import numpy as np

BLUE = (60, 130, 230)
GREEN = (40, 180, 80)
ORANGE = (240, 140, 30)
RED = (230, 40, 40)
GREY = (150, 150, 150)

# Viridis, linearly interpolated from five anchors (no matplotlib import in the workers).
_VIRIDIS_ANCHORS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], float)
VIRIDIS = np.stack([np.interp(np.linspace(0, 1, 256), np.linspace(0, 1, 5), _VIRIDIS_ANCHORS[:, c])
                    for c in range(3)], axis=1).round().astype(np.uint8)
