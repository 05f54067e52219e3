#!/usr/bin/env python
"""Benchmark entry point; same as ``saar-mj bench`` (see ``saar-mj bench --help``)."""

import sys

from saar_mj.cli import main

sys.exit(main(["bench", *sys.argv[1:]]))
