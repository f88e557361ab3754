"""A client of `wksp serve` in Python's standard library: open a session, send one
observation per control step, take the action the server returns, close the session.

    wksp serve RUN --listen 127.0.0.1:7070 &
    python3 examples/policy_client.py 127.0.0.1:7070 --steps 8

A robot loop would send its real state (and, if the session lists `cameras`, each camera's
frame as raw RGB rows; if it says `needs_event`, its VLM's answer every `event_every` steps).
This example sends a made-up state so that it runs anywhere; the protocol is documented in
pipelines/src/serve/protocol.rs.
"""

import argparse
import base64
import json
import math
import urllib.error
import urllib.request


def call(server, method, path, body=None):
    """One request; the JSON reply, or an exception carrying the server's one-line reason."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(f"http://{server}{path}", data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=60) as reply:
            text = reply.read()
            return json.loads(text) if text else None
    except urllib.error.HTTPError as e:
        raise RuntimeError(f"HTTP {e.code}: {json.loads(e.read())['error']}") from None


def rgb_frame(pixels, width, height):
    """A frame as the protocol carries it: raw 8-bit RGB rows, base64."""
    return {"rgb": base64.b64encode(bytes(pixels)).decode(), "width": width, "height": height}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("server", help="host:port of `wksp serve`")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    session = call(args.server, "POST", "/v1/sessions", {"seed": args.seed, "episode": 0})
    print(f"session {session['session']}: a {session['method']} policy, state of {session['state_dim']}, cameras {session['cameras']}")
    for t in range(args.steps):
        step = {"t": t, "state": [math.sin(0.3 * t + k) for k in range(session["state_dim"])]}
        if session["needs_event"] and t % session["event_every"] == 0:
            step["event"] = t == 2
        if session["cameras"]:
            step["frames"] = {camera: rgb_frame([128] * (64 * 64 * 3), 64, 64) for camera in session["cameras"]}
        reply = call(args.server, "POST", f"/v1/sessions/{session['session']}/step", step)
        print(f"t={t} action={[round(a, 4) for a in reply['action']]}{' (new chunk)' if reply['replanned'] else ''}")
    call(args.server, "DELETE", f"/v1/sessions/{session['session']}")


if __name__ == "__main__":
    main()
