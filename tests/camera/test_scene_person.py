"""The rendered scene's person image is scikit-image's astronaut photo, cut out losslessly:
the scene renders the same frames (and INT8 calibration tensors) without scikit-image."""

from __future__ import annotations

import cv2
import numpy as np
from skimage import data as skdata

from app.camera import scene


def test_person_image_is_the_astronaut_cut_out_unchanged() -> None:
    photo = cv2.cvtColor(skdata.astronaut(), cv2.COLOR_RGB2BGR)  # type: ignore[no-untyped-call]
    person = scene._person()
    assert person.dtype == np.uint8 and person.shape == (493, 350, 3)
    assert np.array_equal(person, photo[14:507, 14:364])
    assert not person.flags.writeable
