"""The committed VoxFormers on ImageNet-pretrained EfficientNet-Lite0 features reproduce their
validation numbers (checkpoints/validation.json); test_checkpoints.py scores the others, on
another test worker at the same time."""

import pytest

pytestmark = pytest.mark.repeatability  # numbers made on another machine, reproduced up to rounding


def test_validation_numbers_reproduce_pretrained(reproduces_validation):
    reproduces_validation(pretrained=True)
