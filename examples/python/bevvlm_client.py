#!/usr/bin/env python3
"""Minimal bevvlm client: health check, GetModelInfo, then one Plan with a synthetic BEV tensor.

    python bevvlm_client.py --addr localhost:50051

The BEV tensor is float16 in BEVFusion's native layout: CHW, shape (C, X, Y), rows increasing to
the ego's RIGHT, columns increasing FORWARD, covering +-50 m. A few EGO-frame map polylines
(lane dividers, road boundaries, a centerline, a crossing) go with it.

Python stubs are generated from ../../proto into ./_gen on first use (or by ./gen.sh).

Exit status: 0 plan printed; 1 an RPC failed or the answer was malformed; 2 no connection;
3 the server is up but not SERVING (loading, warming up or draining).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_PROTO_ROOT = HERE.parent.parent / "proto"
GEN_DIR = HERE / "_gen"
PLANNER_SERVICE = "bevvlm.v1.Planner"

EXIT_OK, EXIT_RPC, EXIT_CONNECT, EXIT_NOT_SERVING = 0, 1, 2, 3


# ---- stub generation -------------------------------------------------------------------------

def generate_stubs(proto_root: Path, force: bool = False) -> None:
    """Compile every .proto under proto_root into GEN_DIR (python, grpc and .pyi stubs)."""
    protos = sorted(p.relative_to(proto_root).as_posix() for p in proto_root.rglob("*.proto"))
    if not protos:
        raise SystemExit(f"error: no .proto files under {proto_root}")
    stamp = GEN_DIR / ".stamp"
    newest = max((proto_root / p).stat().st_mtime for p in protos)
    if not force and stamp.exists() and stamp.stat().st_mtime >= newest:
        return

    import grpc_tools
    from grpc_tools import protoc

    well_known = Path(grpc_tools.__file__).parent / "_proto"
    tmp = Path(tempfile.mkdtemp(prefix="_gen.", dir=HERE))
    tmp.chmod(0o755)
    try:
        rc = protoc.main([
            "grpc_tools.protoc",
            f"-I{proto_root}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *protos,
        ])
        if rc != 0:
            raise SystemExit(f"error: protoc failed ({rc}) for {protos} under {proto_root}")
        (tmp / ".stamp").write_text("\n".join(protos) + "\n")
        if GEN_DIR.exists():
            shutil.rmtree(GEN_DIR)
        tmp.rename(GEN_DIR)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def import_stubs(proto_root: Path):
    generate_stubs(proto_root)
    sys.path.insert(0, str(GEN_DIR))
    from bevvlm.v1 import planner_pb2, planner_pb2_grpc  # noqa: E402 (generated)

    return planner_pb2, planner_pb2_grpc


# ---- request construction --------------------------------------------------------------------

def synthetic_bev(channels: int, rows: int, cols: int, extent_m: float, seed: int):
    """A (channels, rows, cols) float16 BEV feature map in BEVFusion's (C, X, Y) layout.

    Row r covers y = +extent - (r + 0.5) * cell (row direction RIGHT = -y); column c covers
    x = -extent + (c + 0.5) * cell (column direction FORWARD = +x). The features are random
    mixtures of a straight two-lane road, its lane markings and a vehicle 20 m ahead in the
    left lane, plus noise, so that a PCA of them shows structure.
    """
    import numpy as np

    cell_r, cell_c = 2 * extent_m / rows, 2 * extent_m / cols
    y = extent_m - (np.arange(rows) + 0.5) * cell_r
    x = -extent_m + (np.arange(cols) + 0.5) * cell_c
    yy, xx = np.meshgrid(y, x, indexing="ij")  # (rows, cols)
    road = (np.abs(yy) < 5.25).astype(np.float32)
    markings = np.exp(-((np.abs(yy) - 1.75) ** 2) / 0.05, dtype=np.float32) * road
    edges = np.exp(-((np.abs(yy) - 5.25) ** 2) / 0.1, dtype=np.float32)
    vehicle = np.exp(-(((xx - 20.0) / 2.3) ** 2 + ((yy - 3.5) / 1.0) ** 2), dtype=np.float32)
    bases = np.stack([road, markings, edges, vehicle, np.full_like(road, 0.1)])  # (5, rows, cols)

    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(channels, bases.shape[0])).astype(np.float32)
    feats = np.tensordot(mix, bases, axes=1)  # (channels, rows, cols)
    feats += 0.05 * rng.standard_normal(feats.shape, dtype=np.float32)
    return np.ascontiguousarray(feats, dtype="<f2")  # little-endian float16, C-contiguous


def build_request(pb, channels: int, grid: int, speed: float, seed: int, priority: str = "normal"):
    extent = 50.0
    bev = synthetic_bev(channels, grid, grid, extent, seed)

    def line(cls, pts):
        return pb.MapElement(map_class=cls, frame=pb.FRAME_EGO,
                             points=[pb.Point2(x=float(px), y=float(py)) for px, py in pts])

    xs = range(-30, 51, 10)
    map_elements = [
        line(pb.MAP_CLASS_LANE_DIVIDER, [(px, 1.75) for px in xs]),
        line(pb.MAP_CLASS_LANE_DIVIDER, [(px, -1.75) for px in xs]),
        line(pb.MAP_CLASS_ROAD_BOUNDARY, [(px, 5.25) for px in xs]),
        line(pb.MAP_CLASS_ROAD_BOUNDARY, [(px, -5.25) for px in xs]),
        line(pb.MAP_CLASS_LANE_CENTERLINE, [(px, 0.0) for px in xs]),
        line(pb.MAP_CLASS_PED_CROSSING, [(30, 5.25), (34, 5.25), (34, -5.25), (30, -5.25)]),
    ]
    request = pb.PlanRequest(
        request_id=f"example-{uuid.uuid4().hex[:12]}",
        bev=pb.BevTensor(
            data=bev.tobytes(),
            shape=list(bev.shape),
            dtype=pb.DTYPE_F16,
            layout=pb.LAYOUT_CHW,
            extent=pb.Extent(x_min=-extent, x_max=extent, y_min=-extent, y_max=extent),
            row_direction=pb.AXIS_DIRECTION_RIGHT,
            col_direction=pb.AXIS_DIRECTION_FORWARD,
        ),
        map_elements=map_elements,
        ego_status=pb.EgoStatus(velocity_x=speed),
        command=pb.DRIVING_COMMAND_STRAIGHT,
        timestamp_us=int(time.time() * 1e6),
    )
    if hasattr(pb, "PRIORITY_NORMAL"):  # PlanRequest.priority (queueing level)
        request.priority = getattr(pb, f"PRIORITY_{priority.upper()}")
    return request


# ---- gRPC ------------------------------------------------------------------------------------

def make_channel(args):
    import grpc

    options = [
        ("grpc.max_send_message_length", args.max_message_bytes),
        ("grpc.max_receive_message_length", 16 * 1024 * 1024),
    ]
    if args.lb:
        # With a multi-address target such as dns:///bevvlm-headless.<ns>.svc.cluster.local:50051
        options.append(("grpc.lb_policy_name", args.lb))
    if args.tls_server_name:
        options.append(("grpc.ssl_target_name_override", args.tls_server_name))
    if args.tls_ca or args.tls_cert:
        def read(p):
            return Path(p).read_bytes() if p else None

        creds = grpc.ssl_channel_credentials(
            root_certificates=read(args.tls_ca),
            private_key=read(args.tls_key),
            certificate_chain=read(args.tls_cert),
        )
        return grpc.secure_channel(args.addr, creds, options=options)
    return grpc.insecure_channel(args.addr, options=options)


def rpc_error(what: str, err) -> int:
    code = err.code()
    print(f"error: {what} failed: {code.name if code else '?'}: {err.details()}", file=sys.stderr)
    return EXIT_RPC


def run(args) -> int:
    import grpc
    from google.protobuf import json_format
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    pb, pb_grpc = import_stubs(Path(args.proto_root))

    channel = make_channel(args)
    try:
        grpc.channel_ready_future(channel).result(timeout=args.connect_timeout)
    except grpc.FutureTimeoutError:
        print(f"error: could not connect to {args.addr} within {args.connect_timeout:g} s "
              f"(is the server running and reachable? TLS settings right?)", file=sys.stderr)
        channel.close()
        return EXIT_CONNECT

    with channel:
        # 1. health
        health = health_pb2_grpc.HealthStub(channel)
        try:
            status = health.Check(health_pb2.HealthCheckRequest(service=PLANNER_SERVICE),
                                  timeout=args.timeout)
        except grpc.RpcError as e:
            return rpc_error(f"grpc.health.v1.Health/Check({PLANNER_SERVICE})", e)
        status_name = health_pb2.HealthCheckResponse.ServingStatus.Name(status.status)
        print(f"server   {args.addr}  health({PLANNER_SERVICE}) = {status_name}")
        if status.status != health_pb2.HealthCheckResponse.SERVING:
            print("error: server is not SERVING (model loading / warming up, or draining)",
                  file=sys.stderr)
            return EXIT_NOT_SERVING

        stub = pb_grpc.PlannerStub(channel)

        # 2. model info
        try:
            info = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=args.timeout)
        except grpc.RpcError as e:
            return rpc_error("GetModelInfo", e)
        print(f"model    {info.model_id} (planner {info.planner}), image {info.image_size} px, "
              f"{info.num_waypoints} waypoints every {info.waypoint_dt:g} s, "
              f"expected channels {info.expected_channels or 'any'}, frozen PCA {info.frozen_pca}")

        channels = info.expected_channels or args.channels
        lim = info.limits
        if lim.max_channels and channels > lim.max_channels:
            print(f"error: {channels} channels exceed the server's limit {lim.max_channels}",
                  file=sys.stderr)
            return EXIT_RPC
        if lim.max_grid_dim and args.grid > lim.max_grid_dim:
            print(f"error: grid {args.grid} exceeds the server's limit {lim.max_grid_dim}",
                  file=sys.stderr)
            return EXIT_RPC

        # 3. plan
        request = build_request(pb, channels, args.grid, args.speed, args.seed, args.priority)
        size = request.ByteSize()
        if lim.max_message_bytes and size > lim.max_message_bytes:
            print(f"error: request is {size} bytes, the server accepts {lim.max_message_bytes}",
                  file=sys.stderr)
            return EXIT_RPC
        shape = "x".join(map(str, request.bev.shape))
        print(f"request  {request.request_id}: BEV {shape} f16 CHW (RIGHT, FORWARD, +-50 m), "
              f"{len(request.map_elements)} map elements, {size / 1e6:.1f} MB")
        try:
            response = stub.Plan(request, timeout=args.timeout)
        except grpc.RpcError as e:
            return rpc_error("Plan", e)

    if args.json:
        print(json_format.MessageToJson(response, preserving_proto_field_name=True))
    t = response.timings
    print(f"plan     model {response.model_id}, fallback "
          f"{'yes (' + response.fallback_reason + ')' if response.fallback else 'no'}, "
          f"total {t.total_ms:.1f} ms (queue {t.queue_ms:.1f}, vision {t.vision_ms:.1f}, "
          f"prefill {t.prefill_ms:.1f}, decode {t.decode_tokens_ms:.1f})")
    if response.generated_text:
        print(f"text     {response.generated_text!r}")
    print("   t [s]     x [m]     y [m]   (EGO frame: x forward, y left)")
    for w in response.waypoints:
        print(f"   {w.t:5.2f}  {w.x:8.2f}  {w.y:8.2f}")
    if len(response.waypoints) != 6:
        print(f"error: expected 6 waypoints, got {len(response.waypoints)}", file=sys.stderr)
        return EXIT_RPC
    return EXIT_OK


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--addr", default="localhost:50051",
                    help="server address, e.g. localhost:50051 or "
                         "dns:///bevvlm-headless.bevvlm.svc.cluster.local:50051 (default %(default)s)")
    ap.add_argument("--timeout", type=float, default=60.0,
                    help="deadline per RPC in seconds (default %(default)s)")
    ap.add_argument("--connect-timeout", type=float, default=5.0,
                    help="seconds to wait for the connection (default %(default)s)")
    ap.add_argument("--channels", type=int, default=64,
                    help="BEV channels when the model accepts any (default %(default)s)")
    ap.add_argument("--grid", type=int, default=200,
                    help="BEV rows = cols; 200 gives 0.5 m cells over +-50 m (default %(default)s)")
    ap.add_argument("--speed", type=float, default=8.0, help="ego forward speed, m/s")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic features")
    ap.add_argument("--priority", choices=["normal", "high", "low"], default="normal",
                    help="queueing priority of the request (default %(default)s)")
    ap.add_argument("--max-message-bytes", type=int, default=100 * 1024 * 1024,
                    help="client send limit (the server's default is 100 MiB)")
    ap.add_argument("--lb", choices=["round_robin", "pick_first"],
                    help="client-side load-balancing policy (use with a dns:/// target)")
    ap.add_argument("--tls-ca", help="PEM CA bundle: use TLS and verify the server with it")
    ap.add_argument("--tls-cert", help="PEM client certificate (mTLS)")
    ap.add_argument("--tls-key", help="PEM client key (mTLS)")
    ap.add_argument("--tls-server-name", help="expected server name if it differs from --addr")
    ap.add_argument("--json", action="store_true", help="also print the PlanResponse as JSON")
    ap.add_argument("--proto-root", default=os.environ.get("BEVVLM_PROTO_ROOT", DEFAULT_PROTO_ROOT),
                    help="directory holding bevvlm/v1/*.proto (default %(default)s)")
    ap.add_argument("--generate-only", action="store_true",
                    help="(re)generate the stubs into ./_gen and exit")
    args = ap.parse_args(argv)

    if args.generate_only:
        generate_stubs(Path(args.proto_root), force=True)
        print(f"generated stubs in {GEN_DIR}")
        return EXIT_OK
    if bool(args.tls_cert) != bool(args.tls_key):
        ap.error("--tls-cert and --tls-key go together")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
