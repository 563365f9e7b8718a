"""Every frame on every interface of this network namespace, until SIGINT or SIGTERM: what a listener on
the fleet's network sees of its DDS traffic, whatever it subscribes to. Needs root (a packet socket).

    ip netns exec NS python packet_capture.py OUT   # prints "capturing" once it is, writes OUT when stopped
"""

import signal
import socket
import sys

ETH_P_ALL = 0x0003


def main(out: str) -> None:
    capture = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(ETH_P_ALL))
    capture.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 << 20)
    capture.settimeout(0.2)
    stopping = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.append(True))
    frames = []
    print("capturing", flush=True)
    while not stopping:
        try:
            frames.append(capture.recv(1 << 16))
        except (TimeoutError, InterruptedError):
            pass
    with open(out, "wb") as f:
        f.write(b"".join(frames))
    print(f"{len(frames)} frames, {sum(map(len, frames))} bytes", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
