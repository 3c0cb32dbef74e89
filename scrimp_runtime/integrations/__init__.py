"""Glue to other ecosystems, one subpackage per ecosystem, each behind its own extra (as POGEMA keeps its
``integrations/`` apart from its core): ``pogema`` (POGEMA and pogema-toolbox, the ``pogema`` extra).

An integration sits on top of the runtime: it may import ``scrimp_runtime.world``, ``scrimp_runtime.planning``
and ``scrimp_runtime.errors``, and its ecosystem's packages (lazily, so that the module imports, and its
API reference builds, where the extra is not installed); the runtime's layers never import it.
"""
