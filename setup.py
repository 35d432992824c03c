"""What pyproject.toml cannot say: the one import namespace ``quadnet`` over the repository's folders.

The layout keeps its folders (``runtime/``, ``trainer/``, ``proto/``); the wheel installs them as
``quadnet.runtime``, ``quadnet.trainer`` and ``quadnet.contract`` (the generated protobuf code), so that the
distribution takes no top-level name of its own besides ``quadnet`` (``proto`` is proto-plus's import name,
``trainer`` Coqui's). The shipped models (``models/``, where ``trainer export`` writes them) and the shipped
flights (two logs of ``data/flights/``) travel as package data of ``quadnet.runtime.core.shipped``'s two
packages.
"""

from setuptools import find_packages, setup

LAYOUT = {"quadnet.runtime": "runtime", "quadnet.trainer": "trainer", "quadnet.contract": "proto/quadnet/v1"}
MODELS_PACKAGE = "quadnet.runtime.models"
FLIGHTS_PACKAGE = "quadnet.runtime.flights"

packages = [MODELS_PACKAGE, FLIGHTS_PACKAGE]
for package, folder in LAYOUT.items():
    packages += [package, *(f"{package}.{sub}" for sub in find_packages(where=folder))]

setup(
    packages=packages,
    package_dir={**LAYOUT, MODELS_PACKAGE: "models", FLIGHTS_PACKAGE: "data/flights"},
)
