"""The Zenoh fleet (extra ``zenoh``): the wire format (``protocol``), one agent process per robot
(``agent``), the manager and local launcher (``manager``), and their command lines (``cli``).

Built on the deployment path: may import ``scrimp_runtime.planning``, ``scrimp_runtime.world``,
``scrimp_runtime.errors``, numpy and zenoh (always lazily, so that the rest of the runtime works
without the extra). Never the training environment or torch.
"""
