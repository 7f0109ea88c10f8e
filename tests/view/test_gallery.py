"""The README gallery: real renders of the built-in mechanisms, small enough to commit."""

import re

import numpy as np
import pytest
from PIL import Image

from hybridmech.sim.family import DOFS
from hybridmech.sim.mechanism import build
from hybridmech.view.render import picture
from tests.helpers.cli import ROOT

IMG = ROOT / "docs" / "img"


def test_readme_gallery_images_exist_and_fit_the_budget():
    readme = (ROOT / "README.md").read_text()
    linked = re.findall(r"\]\((docs/img/[^)]+)\)", readme.split("## Gallery", 1)[1])
    assert {f"docs/img/dof{n}.png" for n in DOFS} <= set(linked) and any(p.endswith(".gif") for p in linked)
    assert all((ROOT / p).is_file() for p in linked)
    assert sum((ROOT / p).stat().st_size for p in linked) <= 2_000_000
    with Image.open(next(ROOT / p for p in linked if p.endswith(".gif"))) as gif:
        assert gif.n_frames > 10 and (ROOT / gif.filename).stat().st_size <= 1_100_000


@pytest.mark.parametrize("dof", DOFS)
def test_pictures_are_renders_of_the_built_in_mechanisms(dof, tmp_path):
    committed = np.asarray(Image.open(IMG / f"dof{dof}.png").convert("RGB"), float)
    picture(build(dof=dof), tmp_path / "fresh.png", width=committed.shape[1], height=committed.shape[0])
    fresh = np.asarray(Image.open(tmp_path / "fresh.png").convert("RGB"), float)
    # The same picture up to GL rounding. Neighbouring mechanisms differ in a few dozen strongly
    # different pixels (dof6 vs dof7: 45), so count those rather than averaging.
    strong = (np.abs(fresh - committed).max(axis=-1) > 30).sum()
    assert strong <= 15, strong
