"""Test-wide settings.

Under CI (the ``CI`` environment variable set) hypothesis runs derandomised, so a CI run
explores the same examples as ``CI=true python -m pytest`` does locally; elsewhere every run
draws fresh examples, which is how new counterexamples are found.
"""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
