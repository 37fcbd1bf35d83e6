"""Skip markers for the tests that need an optional extra; the reason names the pip extra."""

from __future__ import annotations

import pytest

from topmos.extras import available

needs_kiss_icp = pytest.mark.skipif(
    not available("kiss_icp"),
    reason="the odometry extra (kiss-icp) is not installed: pip install 'topmos[odometry]'",
)
needs_rerun = pytest.mark.skipif(
    not available("rerun"),
    reason="the viewer extra (rerun-sdk) is not installed: pip install 'topmos[viewer]'",
)
