"""Probes a running `fare serve --ws-bind` as a hostile client would, and prints what it cost
the server (its descriptors and peak RSS, read from /proc, so run it on the server's machine):

1. N silent TCP connections to the websocket port (nothing sent): how many the server keeps,
   right away and after the handshake timeout;
2. one binary frame of M MiB holding a msgpack list of nils (one byte each on the wire) on a
   completed handshake: the server's answer and its peak RSS before and after.

    fare serve --config config/tiny.toml --ws-bind 127.0.0.1:8765 &
    python scripts/ws_edge_probe.py --addr 127.0.0.1:8765 --pid $! --connections 3000 --nils-mib 24

Standard library only. Raise the client's descriptor limit first (ulimit -n 8192)."""
import argparse
import base64
import os
import resource
import socket
import struct
import time


def fds(pid):
    return len(os.listdir(f'/proc/{pid}/fd'))


def status(pid, key):
    for line in open(f'/proc/{pid}/status'):
        if line.startswith(key + ':'):
            return int(line.split()[1]) * 1024
    return 0


def handshake(addr):
    host, port = addr.rsplit(':', 1)
    s = socket.create_connection((host, int(port)), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f'GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n'
               f'Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n').encode())
    resp = b''
    while b'\r\n\r\n' not in resp:
        chunk = s.recv(4096)
        if not chunk:
            raise RuntimeError(f'handshake refused: {resp!r}')
        resp += chunk
    if not resp.startswith(b'HTTP/1.1 101'):
        raise RuntimeError(f'handshake refused: {resp[:200]!r}')
    return s, resp.split(b'\r\n\r\n', 1)[1]


def read_frame(s, buf):
    while len(buf) < 2:
        buf += s.recv(65536)
    op, n = buf[0] & 0x0f, buf[1] & 0x7f
    off = 2
    if n == 126:
        while len(buf) < 4:
            buf += s.recv(65536)
        n, off = struct.unpack('>H', buf[2:4])[0], 4
    elif n == 127:
        while len(buf) < 10:
            buf += s.recv(65536)
        n, off = struct.unpack('>Q', buf[2:10])[0], 10
    while len(buf) < off + n:
        buf += s.recv(65536)
    return op, buf[off:off + n], buf[off + n:]


def send_binary(s, payload):
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([0x82]) + (bytes([0x80 | n]) if n < 126 else
                            bytes([0x80 | 126]) + struct.pack('>H', n) if n < 65536 else
                            bytes([0x80 | 127]) + struct.pack('>Q', n))
    m = (mask * (n // 4 + 1))[:n]
    body = (int.from_bytes(payload, 'little') ^ int.from_bytes(m, 'little')).to_bytes(n, 'little')
    s.sendall(head + mask + body)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--addr', required=True)
    ap.add_argument('--pid', type=int, required=True)
    ap.add_argument('--connections', type=int, default=3000)
    ap.add_argument('--wait', type=float, default=15, help='seconds to wait for the server to close them')
    ap.add_argument('--nils-mib', type=float, default=24)
    a = ap.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, a.connections + 256)), hard))
    host, port = a.addr.rsplit(':', 1)
    print(f'server pid {a.pid}: {fds(a.pid)} descriptors, peak RSS {status(a.pid, "VmHWM") / 2**20:.0f} MiB')
    socks, refused = [], 0
    for _ in range(a.connections):
        try:
            socks.append(socket.create_connection((host, int(port)), timeout=5))
        except OSError:
            refused += 1
    time.sleep(1)
    print(f'{len(socks)} silent connections opened ({refused} failed to connect): server holds '
          f'{fds(a.pid)} descriptors after 1 s')
    t0 = time.time()
    while time.time() - t0 < a.wait and fds(a.pid) > 64:
        time.sleep(0.5)
    refused_503, closed, still_open = 0, 0, 0
    for s in socks:
        s.setblocking(False)
        try:
            got = s.recv(64)
            refused_503 += got.startswith(b'HTTP/1.1 503')
            closed += got == b''
        except BlockingIOError:
            still_open += 1
        except OSError:
            closed += 1
    print(f'after {time.time() - t0:.1f} s more: server holds {fds(a.pid)} descriptors; of '
          f'{len(socks)} connections {refused_503} were refused with 503 at once, {closed} closed '
          f'silently (the handshake timeout), {still_open} still open')
    for s in socks:
        s.close()
    time.sleep(1)
    n = int(a.nils_mib * 2**20)
    s, rest = handshake(a.addr)
    op, meta, rest = read_frame(s, rest)
    before = status(a.pid, 'VmHWM')
    t0 = time.time()
    send_binary(s, b'\xdd' + struct.pack('>I', n) + b'\xc0' * n)
    op, reply, rest = read_frame(s, rest)
    after = status(a.pid, 'VmHWM')
    print(f'a {a.nils_mib:g} MiB frame of nils: answered in {time.time() - t0:.2f} s with '
          f'{"text" if op == 1 else f"opcode {op}"} {reply[:160].decode(errors="replace")!r}; '
          f'server peak RSS {before / 2**20:.0f} -> {after / 2**20:.0f} MiB (+{(after - before) / 2**20:.0f})')
    s.close()


if __name__ == '__main__':
    main()
