"""`pds viz`: the meshcat scene of every robot on the Zenoh network, kept at `rate_hz`.

Three threads, none of them a controller's:

- meshcat's web server (tornado, its own asyncio loop), serving the viewer from the installed
  meshcat package (offline) on loopback, and forwarding scene commands to the browsers;
- a poller asking each robot's controller for its status (every `STATUS_POLL_S`, for the
  forces of its perturbation sessions) and for its active task when the frame's task revision
  changes (the scene draws the task's streamlines);
- the main loop: each period, it adds the robots whose liveliness token appeared, removes those
  whose token went, and redraws each robot that sent a new frame on its 50 Hz stream.

The fleet client (`pds.clients.sdk.fleet`) keeps the newest frame of each robot and which are alive.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import meshcat
import meshcat.transformations as tf
import numpy as np
import tornado.ioloop
import tornado.web
from meshcat.servers.tree import SceneTree
from meshcat.servers.zmqserver import (
    VIEWER_HTML,
    VIEWER_ROOT,
    StaticFileHandlerNoCache,
    WebSocketHandler,
    ZMQWebSocketBridge,
)

from pds.clients.sdk.fleet import Fleet, LinkError
from pds.clients.sdk.zenoh_session import wait_for_session
from pds.protocol.commands import ActiveTask
from pds.protocol.robots import DEFAULT_ROBOT, RobotModelError, robot_profile
from pds.protocol.state_wire import StateFrame
from pds.protocol.transport import ZenohCredentials, ZenohMode, ZenohTls
from pds.server.control.dynamical_system import FloatArray
from pds.server.viz.scene import RobotScene
from pds.sim_backend.mujoco_backend import robot_mjmodel

_LOG = logging.getLogger(__name__)

STATUS_POLL_S = 0.1
QUERY_TIMEOUT_S = 1.0


class _QuietWebSocketHandler(WebSocketHandler):
    """meshcat's viewer socket without its prints: it wrote "opened: <…WebSocketHandler object at
    0x…>" to stderr for every viewer that connected, and "closed: …" for every one that left."""

    def open(self) -> None:
        self.bridge.websocket_pool.add(self)
        self.bridge.send_scene(self)

    def on_close(self) -> None:
        self.bridge.websocket_pool.discard(self)


class _LoopbackBridge(ZMQWebSocketBridge):
    """meshcat's bridge, bound to `host` only (meshcat binds every interface) and to given
    ports. Sets the attributes the base class's methods use (meshcat 0.3.2)."""

    def __init__(self, zmq_url: str, host: str, port: int) -> None:
        self.host = host
        self.websocket_pool: set[Any] = set()
        self.app = self.make_app()
        self.ioloop = tornado.ioloop.IOLoop.current()
        self.zmq_socket, self.zmq_stream, self.zmq_url = self.setup_zmq(zmq_url)
        self.app.listen(port, address=host)
        self.fileserver_port = port
        self.web_url = f"http://{host}:{port}/static/"
        self.tree = SceneTree()

    def make_app(self) -> tornado.web.Application:
        return tornado.web.Application(
            [
                (
                    r"/static/(.*)",
                    StaticFileHandlerNoCache,
                    {"path": VIEWER_ROOT, "default_filename": VIEWER_HTML},
                ),
                (r"/", _QuietWebSocketHandler, {"bridge": self}),
            ]
        )


class MeshcatServer:
    """meshcat's web server in a thread of this process."""

    def __init__(self, host: str, port: int, zmq_port: int) -> None:
        self._host, self._port, self._zmq_port = host, port, zmq_port
        self._bridge: _LoopbackBridge | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="meshcat", daemon=True)

    @property
    def web_url(self) -> str:
        return f"http://{self._host}:{self._port}/static/"

    @property
    def zmq_url(self) -> str:
        return f"tcp://127.0.0.1:{self._zmq_port}"

    def start(self) -> None:
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise RuntimeError(f"meshcat server: {self._error}") from self._error
        if self._bridge is None:
            raise RuntimeError("meshcat server did not start within 10 s")

    def stop(self) -> None:
        if self._bridge is not None:
            self._bridge.ioloop.add_callback(self._bridge.ioloop.stop)
        self._thread.join(timeout=5.0)

    def _serve(self) -> None:
        asyncio.set_event_loop(asyncio.new_event_loop())
        try:
            self._bridge = _LoopbackBridge(self.zmq_url, self._host, self._port)
        except BaseException as err:
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        self._bridge.run()


class VizNode:
    """The Zenoh side of `pds viz`: newest frames and alive robots (the fleet's), and the
    tasks and session forces the poller fetches."""

    def __init__(self, fleet: Fleet) -> None:
        self._fleet = fleet
        self._lock = threading.Lock()
        self.tasks: dict[str, tuple[int, ActiveTask]] = {}
        """Per robot: the active task, and the task revision it was fetched at."""
        self.forces: dict[str, dict[str, FloatArray]] = {}
        self.models: dict[str, str] = {}
        """Per robot: the robot model its controller says it drives (`backend.model`)."""

    def models_now(self) -> dict[str, str]:
        """The robot model of each robot whose controller has said it."""
        with self._lock:
            return dict(self.models)

    def snapshot(
        self,
    ) -> tuple[set[str], dict[str, StateFrame], dict[str, ActiveTask], dict[str, dict[str, Any]]]:
        """The alive robots, and their frames, tasks and session forces."""
        alive = self._fleet.alive()
        frames = {
            robot: received.frame
            for robot, received in self._fleet.frames().items()
            if robot in alive
        }
        with self._lock:
            for robot in set(self.tasks) - alive:
                del self.tasks[robot]  # a controller that comes back counts revisions anew
            for robot in set(self.forces) - alive:
                del self.forces[robot]
            for robot in set(self.models) - alive:
                del self.models[robot]  # a controller that comes back may drive another
            tasks = {robot: task for robot, (_revision, task) in self.tasks.items()}
            return alive, frames, tasks, dict(self.forces)

    def poll(self, stop: threading.Event) -> None:
        """Poller thread: session forces of the alive robots, and their active tasks when the
        task revision of their frames differs from the one the task was fetched at."""
        while not stop.wait(STATUS_POLL_S):
            alive, frames, _tasks, _forces = self.snapshot()
            for robot in alive:
                found = self._session_forces(robot)
                frame = frames.get(robot)
                with self._lock:
                    if found is not None:
                        forces, model = found
                        self.forces[robot] = forces
                        if model is not None:
                            self.models[robot] = model
                    fetched = self.tasks.get(robot)
                if frame is None or (fetched is not None and fetched[0] == frame.task_revision):
                    continue
                try:
                    active = self._fleet.active_task(robot)
                except LinkError:
                    continue  # asked again at the next poll
                with self._lock:
                    self.tasks[robot] = (frame.task_revision, active)

    def _session_forces(self, robot: str) -> tuple[dict[str, FloatArray], str | None] | None:
        """The force of each open session, by its place in the status (sessions have no
        public id), and the robot model the controller drives; None without a status."""
        try:
            status = self._fleet.status(robot)
        except LinkError:
            return None
        forces = {
            f"session-{index}": np.asarray(s.force_N, dtype=float)
            for index, s in enumerate(status.sessions)
        }
        return forces, None if status.backend is None else status.backend.model


def _frame_the_arm(visualizer: meshcat.Visualizer) -> None:
    """Aim the default camera at a 1.3 m arm from the front-left: meshcat's default view is
    made for a 3 m scene. Its camera node is three.js's y-up frame: position (x, up, −y)."""
    visualizer["/Cameras/default"].set_transform(tf.translation_matrix([0.0, 0.0, 0.45]))
    visualizer["/Cameras/default/rotated/<object>"].set_property("position", [1.8, 1.1, 1.4])


def run_viz(
    connect: list[str],
    host: str,
    port: int,
    zmq_port: int,
    rate_hz: float,
    stop: threading.Event,
    robot_model: str = DEFAULT_ROBOT,
    credentials: ZenohCredentials | None = None,
    mode: ZenohMode = "peer",
    tls: ZenohTls | None = None,
    say: Callable[[str], None] = print,
) -> None:
    """Serve the scene until `stop` is set; prints the viewer's URL once it serves.
    Each robot is drawn as the model its controller says it drives (its status's
    `backend.model`), from the model the simulator compiles; `robot_model` until it has said
    (and for a model this process cannot load). `credentials`: who the visualiser is on Zenoh
    (the `observer` role); None: none. `mode`: "client" behind a router, which it waits for
    (`wait_for_session`, its notes to `say`) before it serves; `tls`: for `tls/` endpoints."""
    models = {robot_model: robot_mjmodel(robot_profile(robot_model))}

    def model_of(name: str | None) -> tuple[str, Any]:
        if name is not None and name not in models:
            try:
                models[name] = robot_mjmodel(robot_profile(name))
            except (RobotModelError, ValueError) as err:
                _LOG.warning(
                    "pds viz: cannot draw robot model %r (%s); drawing %s", name, err, robot_model
                )
                models[name] = models[robot_model]
        chosen = robot_model if name is None else name
        return chosen, models[chosen]

    session = wait_for_session(connect, credentials, mode, stop, say, tls)
    if session is None:
        return
    server = MeshcatServer(host, port, zmq_port)
    server.start()
    visualizer = meshcat.Visualizer(zmq_url=server.zmq_url)
    visualizer["pds"].delete()
    _frame_the_arm(visualizer)
    fleet = Fleet(session, owns_session=True, timeout_s=QUERY_TIMEOUT_S)
    node = VizNode(fleet)
    poller = threading.Thread(target=node.poll, args=(stop,), name="viz-poller", daemon=True)
    poller.start()
    print(f"pds viz: serving meshcat at {server.web_url}", flush=True)
    scenes: dict[str, RobotScene] = {}
    drawn_as: dict[str, str] = {}
    drawn: dict[str, int] = {}
    slots: dict[str, int] = {}
    period = 1.0 / rate_hz
    try:
        next_draw = time.monotonic()
        while not stop.is_set():
            alive, frames, tasks, forces = node.snapshot()
            said = node.models_now()
            for robot in sorted(scenes.keys() - alive):
                scenes.pop(robot).remove()
                drawn.pop(robot, None)
            for robot in sorted(alive):
                name, model = model_of(said.get(robot))
                if robot in scenes and drawn_as[robot] == name:
                    continue
                if robot in scenes:  # its controller said another model: drawn anew
                    scenes.pop(robot).remove()
                    drawn.pop(robot, None)
                slot = slots.setdefault(robot, len(slots))
                scenes[robot] = RobotScene(visualizer, robot, model, slot)
                drawn_as[robot] = name
            for robot, scene in scenes.items():
                if robot in tasks:
                    scene.set_task(tasks[robot].task)
                frame = frames.get(robot)
                if frame is not None and drawn.get(robot) != frame.sequence:
                    drawn[robot] = frame.sequence
                    scene.update(frame)
                    scene.set_forces(forces.get(robot, {}), frame.ee_position)
            next_draw += period
            wait = next_draw - time.monotonic()
            if wait < 0:
                next_draw = time.monotonic()  # behind: skip, do not burst
            elif stop.wait(wait):
                break
    finally:
        stop.set()
        poller.join(timeout=5.0)
        fleet.close()
        with contextlib.suppress(Exception):
            server.stop()
