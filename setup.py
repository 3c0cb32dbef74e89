"""The one compiled part: BFS distance fields (optional: without a C compiler the numpy form is used)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("scrimp_runtime.world._bfs", ["scrimp_runtime/world/_bfs.c"], optional=True)])
