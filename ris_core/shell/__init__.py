"""The asyncio shells: the UDP socket around the endpoint core, the interpreter that carries a
node's commands out, and what every daemon's command line shares (arguments, signals, exit codes)."""
