"""The compiled parts: BFS distance fields, keyed hashing and observation channels (optional: without a
C compiler the numpy forms are used, with the same results)."""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension("scrimp_runtime.world._bfs", ["scrimp_runtime/world/_bfs.c"], optional=True),
    Extension("scrimp_runtime.world._keyed", ["scrimp_runtime/world/_keyed.c"], optional=True),
    Extension("scrimp_runtime.world._observe", ["scrimp_runtime/world/_observe.c"], optional=True),
])
