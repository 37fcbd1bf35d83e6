import numpy as np
import pytest

from tests.helpers.baseline_scene import make_sample
from tests.pretext.test_occ4d import CFG as OCC_CFG
from tests.pretext.test_uno import CFG as UNO_CFG
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.pretext.also import AlsoConfig, AlsoTask
from topmos.pretext.occ4d import Occ4DTask
from topmos.pretext.uno import UnoTask
from topmos.viz.targets import plot_method_targets


@pytest.mark.parametrize(
    "task",
    [AlsoTask(8, AlsoConfig(n_queries=120)), Occ4DTask(8, OCC_CFG), UnoTask(8, UNO_CFG)],
    ids=["also", "occ4d", "uno"],
)
def test_target_pictures_are_written(task, tmp_path):
    sample = make_sample(n_future=3, n_az=120, n_el=10)
    aug = Augmentation.sample(np.random.default_rng(3), AugmentConfig(jitter_sigma=0.0))
    out = plot_method_targets(task, sample, tmp_path / f"{task.name}.png", aug=aug, step=1)
    assert out.is_file() and out.stat().st_size > 20_000
    assert not list(tmp_path.glob("*.tmp*"))


def test_unknown_step_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no queries"):
        plot_method_targets(
            UnoTask(8, UNO_CFG), make_sample(n_future=1), tmp_path / "x.png", step=5
        )
