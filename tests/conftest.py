"""Test-session settings: no persistent JAX compilation cache is written from the test run (the commands
turn one on, ``experiments.compilation_cache``); tests that check the cache pass their own folders."""

import os

from experiments.compilation_cache import CACHE_ENV

os.environ[CACHE_ENV] = "off"
