"""Streams a dataset's episodes to a `wksp run` whose source is `kind = "stream"`.

The frames go as one Arrow IPC stream over TCP (pyarrow's streaming format), ended with the
end-of-stream marker; their columns are the dataset's data files' as they are stored, which the
stream source reads like its own frames. See pipelines/src/stream.rs for the protocol.

    python3 examples/stream_sender.py DATASET 127.0.0.1:7070 [--shard K/N] [--cut-after-bytes B]

--shard K/N sends the episodes e with e % N == K, so that N senders share a dataset;
--cut-after-bytes closes the connection after B bytes, as a sender that dies mid-stream would.
"""

import argparse
import glob
import io
import os
import socket
import time

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq


def frames(root, k, n):
    files = sorted(glob.glob(os.path.join(root, "data", "chunk-*", "file-*.parquet")))
    if not files:
        raise SystemExit(f"{root}: no data files under data/chunk-*/")
    table = pa.concat_tables([pq.read_table(f) for f in files])
    episode = table.column("episode_index")
    mine = pc.equal(pc.subtract(episode, pc.multiply(pc.divide(episode, n), n)), k)
    return table.filter(mine)


def connect(host, port, patience=10.0):
    deadline = time.monotonic() + patience
    while True:
        try:
            return socket.create_connection((host, port))
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset")
    parser.add_argument("address", help="host:port of the stream source")
    parser.add_argument("--shard", default="0/1")
    parser.add_argument("--cut-after-bytes", type=int, default=None)
    args = parser.parse_args()
    k, n = (int(x) for x in args.shard.split("/"))
    table = frames(args.dataset, k, n)
    host, port = args.address.rsplit(":", 1)
    episodes = sorted(set(table.column("episode_index").to_pylist()))
    with connect(host, int(port)) as sock:
        # Cutting needs the bytes first; otherwise each episode goes out as it is written.
        out = io.BytesIO() if args.cut_after_bytes is not None else sock.makefile("wb")
        with pa.ipc.new_stream(out, table.schema) as writer:
            for e in episodes:  # one batch per episode, in order, as a recorder sends them
                writer.write_table(table.filter(pc.equal(table.column("episode_index"), e)))
        if args.cut_after_bytes is not None:
            sock.sendall(out.getvalue()[: args.cut_after_bytes])
        else:
            out.close()
    print(f"sent {len(episodes)} episodes to {args.address}")


if __name__ == "__main__":
    main()
