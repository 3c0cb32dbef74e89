"""The compiled parts: BFS distance fields, keyed hashing, observation channels, the episodic buffer, the
joint-move check, the collision shield's step, the guide searches and the reading of Planner.step's inputs (optional: without
a C compiler the numpy and Python forms are used, with the same results)."""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension("scrimp_runtime.world._bfs", ["scrimp_runtime/world/_bfs.c"], optional=True),
    Extension("scrimp_runtime.world._keyed", ["scrimp_runtime/world/_keyed.c"], optional=True),
    Extension("scrimp_runtime.world._observe", ["scrimp_runtime/world/_observe.c"], optional=True),
    Extension("scrimp_runtime.world._buffer", ["scrimp_runtime/world/_buffer.c"], optional=True),
    Extension("scrimp_runtime.world._rules", ["scrimp_runtime/world/_rules.c"], optional=True),
    Extension("scrimp_runtime.planning._pibt", ["scrimp_runtime/planning/_pibt.c"], optional=True),
    Extension("scrimp_runtime.planning._inputs", ["scrimp_runtime/planning/_inputs.c"], optional=True),
    Extension("scrimp_runtime.planning._guide", ["scrimp_runtime/planning/_guide.c"], optional=True),
])
