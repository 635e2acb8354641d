"""An outside DroneCAN peer on a real SocketCAN bus (used by tests/vcan-vm/run-suite.sh).

Listens on the interface with pydronecan's own socketcan driver and prints one JSON object:
how many NodeStatus, esc.Status and esc.RPMCommand messages it saw, from which nodes. Exits 0
when it saw all three kinds, 1 otherwise.

    python dronecan_listen.py vcan0 [seconds]

Once its socket is open and its handlers are registered it prints `ready` on stderr, so that
a caller can start the traffic only then (importing dronecan parses the whole DSDL tree, which
takes tens of seconds on an emulated CPU). It listens until SIGTERM or SIGINT (then it reports
what it saw), or for at most `seconds` (default 5).
"""
import json
import signal
import sys
import time

import dronecan

iface = sys.argv[1]
seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 5.0
stop = False


def on_signal(_signum, _frame):
    global stop
    stop = True


signal.signal(signal.SIGTERM, on_signal)
signal.signal(signal.SIGINT, on_signal)

node = dronecan.make_node(iface, node_id=120)
seen = {"node_status": {}, "esc_status": {}, "rpm_command": {}}


def count(kind):
    def handler(event):
        src = str(event.transfer.source_node_id)
        seen[kind][src] = seen[kind].get(src, 0) + 1
    return handler


node.add_handler(dronecan.uavcan.protocol.NodeStatus, count("node_status"))
node.add_handler(dronecan.uavcan.equipment.esc.Status, count("esc_status"))
node.add_handler(dronecan.uavcan.equipment.esc.RPMCommand, count("rpm_command"))
print("ready", file=sys.stderr, flush=True)
deadline = time.monotonic() + seconds
while not stop and time.monotonic() < deadline:
    try:
        node.spin(0.1)
    except dronecan.transport.TransferError:
        pass
    except InterruptedError:
        pass
print(json.dumps(seen), flush=True)
sys.exit(0 if all(seen.values()) else 1)
