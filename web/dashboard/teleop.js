// The browser master: drag the handle on the pad and the robot's end effector follows through
// the same passive wave channel `pds teleop` uses (the API runs the master's end of it; see
// server/api/routes/teleop.py). The pad spans ±PAD_RANGE_M in y (across) and z (up); x stays 0.
// The page shows the force reflected to the master, the channel's stored energy and the
// coordination error, live. Plain JavaScript, no build step.
"use strict";

(() => {
  const PAD_RANGE_M = 0.1;
  const SEND_MS = 25; // 40 handle messages a second
  const $ = (id) => document.getElementById(id);

  const teleop = {
    socket: null,
    handle: [0, 0, 0], // where the handle is, relative to where the session started [m]
    dragging: false,
    started: false,
    last: null, // the latest "teleop" message
    updates: 0,
    errors: [],
  };
  window.pdsTeleop = teleop;

  const clamp = (value) => Math.max(-1, Math.min(1, value));
  const mm = (value) => (value === null || value === undefined ? "–" : `${(1000 * value).toFixed(1)} mm`);
  const norm = (vector) => Math.hypot(...vector);

  function say(text, isError = false) {
    const message = $("teleop-message");
    message.textContent = text;
    message.classList.toggle("error", isError);
  }

  function padPoint(event) {
    const rect = $("teleop-pad").getBoundingClientRect();
    const across = clamp(((event.clientX - rect.left) / rect.width) * 2 - 1);
    const up = clamp(1 - ((event.clientY - rect.top) / rect.height) * 2);
    return [0, across * PAD_RANGE_M, up * PAD_RANGE_M];
  }

  function toPad(position, canvas) {
    return [
      ((position[1] / PAD_RANGE_M + 1) / 2) * canvas.width,
      ((1 - position[2] / PAD_RANGE_M) / 2) * canvas.height,
    ];
  }

  function draw() {
    const canvas = $("teleop-pad");
    const context = canvas.getContext("2d");
    context.clearRect(0, 0, canvas.width, canvas.height);
    context.strokeStyle = "#d9d9d4";
    context.beginPath();
    context.moveTo(canvas.width / 2, 0);
    context.lineTo(canvas.width / 2, canvas.height);
    context.moveTo(0, canvas.height / 2);
    context.lineTo(canvas.width, canvas.height / 2);
    context.stroke();
    // The axes: world y across, z up, in cm from where the end effector was when the session
    // began (the centre).
    context.fillStyle = "#6b6b66";
    context.font = "10px system-ui, sans-serif";
    context.fillText("y →", canvas.width - 24, canvas.height / 2 - 4);
    context.fillText("z ↑", canvas.width / 2 + 4, 11);
    context.fillText(`±${PAD_RANGE_M * 100} cm`, 4, canvas.height - 4);
    context.fillText("centre: x₀ at the start", canvas.width - 118, canvas.height - 4);
    const dot = (position, fill, radius) => {
      const [px, py] = toPad(position, canvas);
      context.beginPath();
      context.arc(px, py, radius, 0, 2 * Math.PI);
      if (fill) {
        context.fillStyle = fill;
        context.fill();
      } else {
        context.strokeStyle = "#1d1d1b";
        context.lineWidth = 2;
        context.stroke();
        context.lineWidth = 1;
      }
    };
    dot(teleop.handle, "#f3c9a5", 10); // the handle
    const last = teleop.last;
    if (last) {
      dot(last.master_m, "#e8690a", 7); // the master's q (the handle, smoothed)
      if (last.slave_m) dot(last.slave_m, null, 9); // the end effector
    }
  }

  function show(message) {
    teleop.last = message;
    teleop.updates += 1;
    const reflected = message.reflected_N;
    $("teleop-force").textContent =
      `${norm(reflected).toFixed(2)} N (y ${reflected[1].toFixed(2)}, z ${reflected[2].toFixed(2)})`;
    $("teleop-energy").textContent = `${(1000 * message.stored_energy_J).toFixed(2)} mJ`;
    $("teleop-error").textContent = mm(message.error_m);
    $("teleop-slave").textContent = message.slave_m
      ? message.slave_m.map((v) => (1000 * v).toFixed(1)).join(", ") + " mm"
      : "waiting for the robot";
    $("teleop-packets").textContent =
      `${message.received} in, ${message.gaps} periods without one, ${message.clipped} bounded`;
    draw();
  }

  function start() {
    const dashboard = window.pdsDashboard;
    if (!dashboard || !dashboard.robot) {
      say("no robot to teleoperate", true);
      return;
    }
    const token = dashboard.token;
    if (!token) {
      say("teleoperation needs the API token: set it with “API token…”", true);
      return;
    }
    stop();
    teleop.handle = [0, 0, 0];
    teleop.last = null;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const robot = encodeURIComponent(dashboard.robot);
    const socket = new WebSocket(`${scheme}://${location.host}/v1/robots/${robot}/teleop`);
    teleop.socket = socket;
    say("connecting…");
    socket.onopen = () => socket.send(JSON.stringify({ type: "start", token, teleop: { axes: 3 } }));
    socket.onmessage = (event) => {
      const message = JSON.parse(event.data);
      if (message.type === "started") {
        teleop.started = true;
        say(`teleoperating ${message.robot}: drag the handle`);
        $("teleop-stop").disabled = false;
      } else if (message.type === "teleop") {
        show(message);
      } else if (message.type === "error") {
        teleop.errors.push(message.detail);
        say(message.detail, true);
      }
    };
    socket.onclose = () => {
      if (teleop.socket === socket) {
        teleop.socket = null;
        teleop.started = false;
        $("teleop-stop").disabled = true;
        if (!teleop.errors.length || !$("teleop-message").classList.contains("error")) {
          say("stopped");
        }
      }
    };
  }

  function stop() {
    const socket = teleop.socket;
    if (!socket) return;
    teleop.socket = null;
    teleop.started = false;
    if (socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify({ type: "stop" }));
    socket.close();
    $("teleop-stop").disabled = true;
    say("stopped");
  }

  function send() {
    const socket = teleop.socket;
    if (socket && teleop.started && socket.readyState === WebSocket.OPEN) {
      socket.send(JSON.stringify({ type: "handle", position_m: teleop.handle }));
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    const pad = $("teleop-pad");
    pad.addEventListener("pointerdown", (event) => {
      teleop.dragging = true;
      pad.setPointerCapture(event.pointerId);
      teleop.handle = padPoint(event);
      draw();
    });
    pad.addEventListener("pointermove", (event) => {
      if (!teleop.dragging) return;
      teleop.handle = padPoint(event);
      draw();
    });
    const release = () => {
      teleop.dragging = false; // the handle stays where it was let go
    };
    pad.addEventListener("pointerup", release);
    pad.addEventListener("pointercancel", release);
    $("teleop-start").addEventListener("click", start);
    $("teleop-stop").addEventListener("click", stop);
    setInterval(send, SEND_MS);
    draw();
  });
})();
