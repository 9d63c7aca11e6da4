"""The IMU node: processes that publish raw sample batches over zenoh as hardware nodes do.

Sources: ``sim`` (a simulated suit, :mod:`clients.node.sim`), ``replay`` (a BROAD HDF5 trial as
one segment, :mod:`clients.node.replay`) and ``serial`` (CSV lines from a serial device,
:mod:`clients.node.serial_node`).  Every source publishes through
:class:`clients.node.publisher.NodePublisher`: one zenoh publisher (congestion control BLOCK:
dropping raw samples is loss) and one liveliness token per segment.

A node may use the server's wire codec (``server.protocol.wire``), key names (``server.protocol.keys``) and zenoh
configuration builder; it must never import the runtime, the filters or ``api``.
"""
