import numpy as np
import pytest

from ys3am_edge.sim.render import RenderSettings, render_frame

SEED = 4242


def pytest_collection_modifyitems(config, items):
    """Tests marked longfuzz run only when asked for (`pytest -m longfuzz`, as .ci/run does)."""
    if "longfuzz" in (config.option.markexpr or ""):
        return
    skip = pytest.mark.skip(reason="long fuzz run: select it with -m longfuzz")
    for item in items:
        if "longfuzz" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def frames():
    """Six frames, two per weather, rendered once for the whole session."""
    return [render_frame(SEED, i, RenderSettings()) for i in range(6)]


def capsule_signed_distance(points: np.ndarray, axis: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Signed distance of points to a spear's surface, from its truth alone, using the documented
    convention: segment i is a capsule of radius (r_i + r_{i+1}) / 2, the last capsule is shortened
    by its radius so its end sphere touches the apex, and a 25 mm stub of the base radius continues
    the first segment below the soil."""
    axis = np.asarray(axis, float)
    radius = np.asarray(radius, float)
    seg_r = 0.5 * (radius[:-1] + radius[1:])
    a = axis[:-1].copy()
    b = axis[1:].copy()
    d_last = (b[-1] - a[-1]) / np.linalg.norm(b[-1] - a[-1])
    b[-1] = b[-1] - d_last * seg_r[-1]
    d0 = (axis[1] - axis[0]) / np.linalg.norm(axis[1] - axis[0])
    a = np.vstack([axis[0] - 0.025 * d0, a])
    b = np.vstack([axis[0], b])
    seg_r = np.concatenate([[radius[0]], seg_r])
    ba = b - a
    pa = points[:, None, :] - a[None]
    k = np.clip(np.einsum("nsk,sk->ns", pa, ba) / np.einsum("sk,sk->s", ba, ba), 0, 1)
    dist = np.linalg.norm(pa - k[..., None] * ba[None], axis=2) - seg_r[None]
    return dist.min(axis=1)
