"""ris_core: what the three daemons share, in layers.

- ``net``: the protocol, sans-IO (messages, authentication, transactions, the endpoint core);
- ``node``: the loop's events and actions and their translation to wire messages;
- ``shell``: the asyncio side (the UDP socket, daemon start-up, signals, progress);
- ``model``: the physics and geometry (signal model, layouts, optimum, trajectories);
- ``records``: run directories and result files;
- ``drivers``: the hardware (interfaces, registry, links, one module per device);
- ``config``, ``errors``, ``log``, ``userfile``, ``extras``: used by every layer.
"""
