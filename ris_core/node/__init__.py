"""The feedback loop's vocabulary (the cores' events and actions) and its one translation to and
from wire messages: what the nodes, the daemons and the simulator share."""
