#!/usr/bin/env python3
"""A TCP relay that delays a MAVLink link by a known amount each way (issue 36: check the
companion's TIMESYNC latency measurement against a real autopilot).

  python3 scripts/delay_relay.py --listen 127.0.0.1:5800 --to 127.0.0.1:5790 --delay-ms 150

Every chunk of bytes read from either side is written to the other side `--delay-ms` ms
(wall time) after it arrived, in order (a radio's fixed latency; `--jitter-ms J` adds a
uniform draw in [0, J] per chunk, order kept). One client at a time; when it closes, the
relay waits for the next. Loopback only: it refuses addresses outside 127.0.0.0/8.
"""
import argparse
import asyncio
import ipaddress
import random
import sys


def host_port(s):
    host, _, port = s.rpartition(":")
    if not ipaddress.ip_address(host).is_loopback:
        raise argparse.ArgumentTypeError(f"{s}: loopback addresses only")
    return host, int(port)


async def pump(reader, writer, delay_s, jitter_s, rng):
    """Copies reader to writer, each chunk delivered delay (+ jitter) after it arrived."""
    loop = asyncio.get_running_loop()
    queue = asyncio.Queue()
    last_due = 0.0

    async def deliver():
        while True:
            due, data = await queue.get()
            if data is None:
                break
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()

    task = asyncio.create_task(deliver())
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            due = max(loop.time() + delay_s + rng.uniform(0.0, jitter_s), last_due)
            last_due = due
            await queue.put((due, data))
    finally:
        await queue.put((0.0, None))
        await task
        writer.close()


async def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--listen", type=host_port, required=True)
    ap.add_argument("--to", type=host_port, required=True)
    ap.add_argument("--delay-ms", type=float, required=True)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.delay_ms < 0 or a.jitter_ms < 0:
        sys.exit("error: --delay-ms and --jitter-ms must be >= 0")
    rng = random.Random(a.seed)

    async def client(cr, cw):
        try:
            ur, uw = await asyncio.open_connection(*a.to)
        except OSError as e:
            print(f"relay: cannot reach {a.to}: {e}", file=sys.stderr, flush=True)
            cw.close()
            return
        d, j = a.delay_ms / 1000.0, a.jitter_ms / 1000.0
        await asyncio.gather(pump(cr, uw, d, j, rng), pump(ur, cw, d, j, rng),
                             return_exceptions=True)

    server = await asyncio.start_server(client, *a.listen)
    print(f"relay {a.listen[0]}:{a.listen[1]} -> {a.to[0]}:{a.to[1]} delayed {a.delay_ms:g} ms "
          f"each way", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
