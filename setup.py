"""What pyproject.toml cannot say: two packages whose folders are not below their parent package.

The shipped models (``models/``, where ``trainer export`` writes them) and the shipped flights (two logs
of ``data/flights/``) travel in the wheel as package data of ``runtime.core.shipped``'s two packages.
"""

from setuptools import find_packages, setup

MODELS_PACKAGE = "runtime.models"
FLIGHTS_PACKAGE = "runtime.flights"

setup(
    packages=[*find_packages(include=["runtime*", "trainer*", "proto*"]), MODELS_PACKAGE, FLIGHTS_PACKAGE],
    package_dir={MODELS_PACKAGE: "models", FLIGHTS_PACKAGE: "data/flights"},
)
