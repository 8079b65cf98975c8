// The pds dashboard: one robot's live state over the API's WebSocket, and the API's REST routes
// for tasks, gains, hold/resume and pushes. Plain JavaScript, no build step, no network access
// beyond the API that serves it.
"use strict";

const ROBOTS_POLL_MS = 2000;
const RECONNECT_MS = 1000;
const TOKEN_KEY = "pds-api-token";
const IMPULSE = { axis: 1, force_N: 25, duration_s: 0.05 };
const EVENTS_SHOWN = 50;

const SAMPLE_TASK = {
  name: "reach-front",
  ds: {
    type: "linear",
    A: [[-1.5, 0, 0], [0, -1.5, 0], [0, 0, -1.5]],
    attractor: [0.5, 0.1, 0.45],
  },
  controller: { type: "passive_ds", lambdas_Ns_per_m: [100, 100, 100] },
};

const $ = (id) => document.getElementById(id);

const dashboard = {
  robot: null,
  socket: null,
  token: sessionStorage.getItem(TOKEN_KEY),
  sessions: new Map(), // robot → {session, key}: the capability of this page's session
  activeTask: null, // the task name the stream reports
  messages: 0, // state messages received (for tests and the curious)
  last: null,
  network: null, // the relay's latest report (GET /v1/network), null without a relay
  gainsRevision: null, // the task revision the gains form was last filled at
};
window.pdsDashboard = dashboard;

// -- REST -------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

function formatDetail(detail) {
  if (Array.isArray(detail)) {
    // FastAPI's request validation: one line per error, the field path without "body".
    return detail
      .map((error) => {
        const path = (error.loc || []).filter((part) => part !== "body").join(".");
        return path ? `${path}: ${error.msg}` : error.msg;
      })
      .join("\n");
  }
  return typeof detail === "string" ? detail : JSON.stringify(detail);
}

async function api(method, path, body, { auth = false, headers: extra = {} } = {}) {
  for (let attempt = 0; attempt < 2; attempt += 1) {
    const headers = { Accept: "application/json", ...extra };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (auth) {
      if (!dashboard.token && !(await askToken())) {
        throw new ApiError(401, "this action needs the API token");
      }
      headers.Authorization = `Bearer ${dashboard.token}`;
    }
    const response = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    const text = await response.text();
    let data = null;
    try {
      data = text ? JSON.parse(text) : null;
    } catch {
      data = { detail: text };
    }
    if (auth && (response.status === 401 || response.status === 403) && attempt === 0) {
      forgetToken();
      continue; // ask once more, then give up
    }
    if (!response.ok) {
      throw new ApiError(response.status, formatDetail(data && data.detail !== undefined ? data.detail : text));
    }
    return data;
  }
  throw new ApiError(403, "the API refused the token");
}

function forgetToken() {
  dashboard.token = null;
  sessionStorage.removeItem(TOKEN_KEY);
}

function askToken() {
  const dialog = $("token-dialog");
  $("token-input").value = "";
  return new Promise((resolve) => {
    dialog.addEventListener(
      "close",
      () => {
        const token = $("token-input").value.trim();
        if (dialog.returnValue === "save" && token) {
          dashboard.token = token;
          sessionStorage.setItem(TOKEN_KEY, token);
          resolve(true);
        } else {
          resolve(false);
        }
      },
      { once: true },
    );
    dialog.showModal();
  });
}

function say(id, text, isError = false) {
  const element = $(id);
  element.textContent = text;
  element.classList.toggle("error", isError);
}

async function attempt(messageId, action) {
  try {
    say(messageId, await action());
  } catch (error) {
    say(messageId, `${error.status ? `${error.status}: ` : ""}${error.message}`, true);
  }
}

// -- plots ------------------------------------------------------------------------------------

const plots = {
  tank: new Plot($("plot-tank"), [{ label: "tank", color: "#e8690a" }]),
  energy: new Plot($("plot-energy"), [
    { label: "storage", color: "#1565c0" },
    { label: "supplied", color: "#2e7d32" },
    { label: "dissipated", color: "#6a1b9a" },
    { label: "residual", color: "#c62828" },
  ]),
  force: new Plot($("plot-force"), [{ label: "‖f‖", color: "#c62828" }]),
  tracking: new Plot($("plot-tracking"), [
    { label: "distance", color: "#1565c0" },
    { label: "‖ẋ − f‖", color: "#e8690a" },
  ]),
  contact: new Plot($("plot-contact"), [
    { label: "measured", color: "#2e7d32" },
    { label: "desired", color: "#37474f" },
  ]),
};

function drawPlots() {
  Object.values(plots).forEach((plot) => plot.draw());
  requestAnimationFrame(drawPlots);
}

// -- the live stream --------------------------------------------------------------------------

function setBadge(id, state, text) {
  const badge = $(id);
  badge.dataset.state = state;
  badge.textContent = text;
}

function onState(message) {
  dashboard.messages += 1;
  dashboard.last = message;
  const energy = message.energy;
  const t = message.time_s;
  plots.tank.push(t, [energy.tank_J]);
  plots.energy.push(t, [energy.storage_J, energy.supplied_J, energy.dissipated_J, energy.residual_J]);
  plots.force.push(t, [message.external_force_N]);
  plots.tracking.push(t, [message.distance_to_attractor_m, message.velocity_error_m_s]);
  showContact(message);
  setBadge("connection", "connected", "connected");
  setBadge("mode", message.mode, `mode: ${message.mode}`);
  $("task-name").textContent = message.task || "–";
  $("time").textContent = `${message.time_s.toFixed(2)} s (tick ${message.sequence})`;
  $("tank-value").textContent = `${formatNumber(energy.tank_J)} J`;
  // The verdict is on every interval (the residual's largest rise, not its value) and covers
  // every check of the audit: the tank's, and the remote ports'.
  const verdict = message.passive ? "passive" : `NOT passive: ${message.failed_checks.join(", ")}`;
  $("residual-value").textContent =
    `${verdict}: largest rise ${formatNumber(energy.drawup_J)} J of the ` +
    `${formatNumber(energy.tolerance_J)} J tolerance (residual now ${formatNumber(energy.residual_J)} J)`;
  $("port-value").textContent =
    energy.port_in_J || energy.port_out_J || message.port_interventions
      ? `${formatNumber(energy.port_out_J)} J delivered of ${formatNumber(energy.port_in_J)} J put in, ` +
        `${message.port_interventions} ticks limited`
      : "none";
  $("force-value").textContent = `${formatNumber(message.external_force_N)} N`;
  $("distance-value").textContent =
    message.distance_to_attractor_m === null ? "–" : `${formatNumber(message.distance_to_attractor_m)} m`;
  $("position-value").textContent = message.ee_position.map((v) => v.toFixed(3)).join(", ") + " m";
  if (message.task !== dashboard.activeTask) {
    dashboard.activeTask = message.task;
    markActiveTask();
  }
  if (message.task_revision !== dashboard.gainsRevision) {
    dashboard.gainsRevision = message.task_revision;
    showActiveGains();
  }
}

// A contact task's normal force, measured against what its force term asks (docs/contact.md);
// the plot and the setpoint show only while one runs.
function showContact(message) {
  const desired = message.normal_force_desired_N;
  const contact = desired !== null && desired !== undefined;
  $("contact-figure").hidden = !contact;
  $("contact-controls").hidden = !contact;
  if (!contact) {
    $("contact-value").textContent = "no contact task";
    return;
  }
  plots.contact.push(message.time_s, [message.normal_force_N, desired]);
  $("contact-value").textContent =
    `${formatNumber(message.normal_force_N)} N measured, ${formatNumber(desired)} N asked`;
}

// The gains form shows the running task's gains (not a default that "Send" would impose),
// refreshed at every task switch and gain change, unless the user is editing it.
async function showActiveGains() {
  const robot = dashboard.robot;
  if (!robot) return;
  let active;
  try {
    active = await api("GET", `/v1/robots/${robot}/task`);
  } catch {
    return;
  }
  if (robot !== dashboard.robot) return;
  const controller = active.task.controller;
  const editing = (id) => document.activeElement === $(id);
  if (controller.type === "passive_ds") {
    const lambdas = controller.lambdas_Ns_per_m;
    if (!editing("lambda1")) $("lambda1").value = lambdas[0];
    if (!editing("lambda2")) $("lambda2").value = lambdas.length > 1 ? lambdas[1] : lambdas[0];
  }
  if (active.task.contact && !editing("contact-force")) {
    $("contact-force").value = active.task.contact.force_N;
  }
}

async function sendContactForce() {
  const force = Number($("contact-force").value);
  await api("PUT", `/v1/robots/${dashboard.robot}/gains`, { contact_force_N: force }, { auth: true });
  return `contact force set to ${force} N`;
}

function showEvent(event) {
  const item = document.createElement("li");
  item.dataset.event = event.event;
  item.textContent = `${event.time_s.toFixed(2)} s  ${event.event}: ${event.detail}`;
  const list = $("events");
  list.prepend(item);
  while (list.children.length > EVENTS_SHOWN) list.lastChild.remove();
}

async function loadEvents(robot) {
  $("events").replaceChildren();
  const recent = await api("GET", `/v1/robots/${encodeURIComponent(robot)}/events?limit=${EVENTS_SHOWN}`);
  recent.data.forEach((event) => showEvent({ ...event, event: event.type }));
}

function connect(robot) {
  if (dashboard.socket) {
    dashboard.socket.onclose = null;
    dashboard.socket.close();
  }
  Object.values(plots).forEach((plot) => plot.clear());
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const socket = new WebSocket(`${scheme}://${location.host}/v1/robots/${encodeURIComponent(robot)}/stream`);
  dashboard.socket = socket;
  setBadge("connection", "waiting", "connecting…");
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "state") onState(message);
    else if (message.type === "event") showEvent(message);
    else if (message.type === "waiting") setBadge("connection", "waiting", "waiting for state");
    else if (message.type === "stale") setBadge("connection", "stale", `stale (${message.age_s} s)`);
  };
  socket.onclose = () => {
    setBadge("connection", "disconnected", "disconnected");
    setTimeout(() => {
      if (dashboard.robot === robot && dashboard.socket === socket) connect(robot);
    }, RECONNECT_MS);
  };
}

async function pollRobots() {
  try {
    const listed = await api("GET", "/v1/robots");
    const robots = listed.data;
    const select = $("robot");
    const shown = [...select.options].map((option) => option.value);
    const wanted = dashboard.robot && !robots.includes(dashboard.robot) ? [...robots, dashboard.robot] : robots;
    if (shown.join() !== wanted.join()) {
      select.replaceChildren(...wanted.map((robot) => new Option(robot, robot)));
    }
    if (!dashboard.robot && robots.length) chooseRobot(new URLSearchParams(location.search).get("robot") || robots[0]);
    else if (dashboard.robot) select.value = dashboard.robot;
    showBackend((listed.robots || []).find((summary) => summary.robot === dashboard.robot));
  } catch (error) {
    setBadge("connection", "disconnected", `API: ${error.message}`);
  }
  setTimeout(pollRobots, ROBOTS_POLL_MS);
}

// What the selected robot's controller drives: MuJoCo in its process, or a driver over the
// bridge (a real arm, or pds fake-robot: the controller cannot tell them apart), and why it
// cannot be driven now, if it cannot.
function showBackend(summary) {
  const backend = summary && summary.backend;
  if (!backend) {
    setBadge("backend", "unknown", "backend: –");
    return;
  }
  const what = backend.simulated ? "simulated" : "real arm (or pds fake-robot)";
  const text = `${backend.kind} · ${backend.model} · ${what}`;
  setBadge("backend", backend.problem ? "holding" : backend.simulated ? "simulated" : "real", text);
  $("backend").title = backend.problem ? `cannot be driven now: ${backend.problem}` : "what the controller drives";
}

function chooseRobot(robot) {
  dashboard.robot = robot;
  dashboard.gainsRevision = null; // this robot's gains, at its first frame
  $("robot").value = robot;
  // The past from the REST route first, then the stream's new events on top.
  loadEvents(robot)
    .catch(() => {})
    .finally(() => connect(robot));
}

// -- tasks ------------------------------------------------------------------------------------

async function loadTasks() {
  const tasks = (await api("GET", "/v1/tasks?limit=1000")).data;
  const rows = tasks.map((task) => {
    const row = document.createElement("tr");
    row.dataset.taskName = task.spec.name;
    const name = document.createElement("td");
    name.textContent = task.name;
    const attractor = document.createElement("td");
    attractor.textContent = task.spec.ds.attractor ? task.spec.ds.attractor.join(", ") : "(model)";
    const cell = document.createElement("td");
    const button = document.createElement("button");
    button.type = "button";
    button.textContent = "Activate";
    button.className = "activate";
    button.addEventListener("click", () => attempt("task-message", () => activate(task)));
    cell.append(button);
    row.append(name, attractor, cell);
    return row;
  });
  $("tasks").tBodies[0].replaceChildren(...rows);
  markActiveTask();
}

function markActiveTask() {
  for (const row of $("tasks").tBodies[0].rows) {
    row.classList.toggle("active", row.dataset.taskName === dashboard.activeTask);
  }
}

async function activate(task) {
  if (!dashboard.robot) throw new ApiError(0, "no robot selected");
  say("task-message", `switching ${dashboard.robot} to ${task.name}…`);
  const status = await api("PUT", `/v1/robots/${dashboard.robot}/task`, { task_id: task.id }, { auth: true });
  return `${dashboard.robot} runs ${status.task}`;
}

async function submitTask(andActivate) {
  const error = $("task-error");
  error.hidden = true;
  let spec;
  try {
    spec = JSON.parse($("task-spec").value);
  } catch (syntax) {
    error.textContent = `not JSON: ${syntax.message}`;
    error.hidden = false;
    return;
  }
  try {
    const task = await api("POST", "/v1/tasks", { spec }, { auth: true });
    await loadTasks();
    say("task-message", `stored ${task.name} (${task.id})`);
    if (andActivate) await attempt("task-message", () => activate(task));
  } catch (failure) {
    error.textContent = `${failure.status}: ${failure.message}`;
    error.hidden = false;
  }
}

// -- gains, hold, pushes ----------------------------------------------------------------------

async function sendGains() {
  const lambda1 = Number($("lambda1").value);
  const lambda2 = Number($("lambda2").value);
  const ramp = Number($("gain-ramp").value);
  const target = [lambda1, lambda2, lambda2];
  let body = { lambdas_Ns_per_m: target };
  if (ramp > 0) {
    const active = await api("GET", `/v1/robots/${dashboard.robot}/task`);
    const controller = active.task.controller;
    const now = controller.lambdas_Ns_per_m || target;
    const from = now.length === 1 ? [now[0], now[0], now[0]] : now;
    body = {
      schedule: {
        variable: "time",
        points: [
          { at: 0, lambdas_Ns_per_m: from },
          { at: ramp, lambdas_Ns_per_m: target },
        ],
      },
    };
  }
  await api("PUT", `/v1/robots/${dashboard.robot}/gains`, body, { auth: true });
  return ramp > 0 ? `gains ramp to ${target.join(", ")} over ${ramp} s` : `gains ${target.join(", ")}`;
}

async function session(robot) {
  if (!dashboard.sessions.has(robot)) {
    const body = { limits: { max_force_N: 100 }, label: "dashboard" };
    const opened = await api("POST", `/v1/robots/${robot}/perturbations`, body, { auth: true });
    // The key is the session's capability: kept in this page's memory only.
    dashboard.sessions.set(robot, { session: opened.session, key: opened.key });
  }
  return dashboard.sessions.get(robot);
}

async function push(axis, magnitude, duration) {
  const robot = dashboard.robot;
  if (!robot) throw new ApiError(0, "no robot selected");
  const force = [0, 0, 0];
  force[axis] = magnitude;
  const body = { force_N: force, duration_s: duration };
  for (let tries = 0; tries < 2; tries += 1) {
    const owned = await session(robot);
    try {
      await api("POST", `/v1/robots/${robot}/perturbations/${owned.session}/pulses`, body, {
        auth: true,
        headers: { "X-Session-Key": owned.key },
      });
      const pushing = `pushing ${force.join(", ")} N for ${duration} s`;
      // Said while it lasts: once the pulse has ended, the message says so.
      setTimeout(() => {
        if ($("push-message").textContent === pushing) {
          say("push-message", `pushed ${force.join(", ")} N for ${duration} s`);
        }
      }, duration * 1000);
      return pushing;
    } catch (error) {
      // An expired, closed or exhausted session: open a new one once.
      if ((error.status === 404 || error.status === 409) && tries === 0) dashboard.sessions.delete(robot);
      else throw error;
    }
  }
  throw new ApiError(0, "no perturbation session");
}

// -- start ------------------------------------------------------------------------------------

// -- network (pds relay) ----------------------------------------------------------------------

const NETWORK_POLL_MS = 1000;

function formatMs(value) {
  return value === null || value === undefined ? "–" : `${value.toFixed(1)} ms`;
}

function showNetwork(network) {
  const first = dashboard.network === null && network !== null;
  dashboard.network = network;
  $("network-absent").hidden = network !== null;
  $("network-controls").hidden = network === null;
  if (network === null) return;
  if (first) {
    // The inputs start at the relay's setting (downstream's), not empty.
    const spec = network.downstream.spec;
    $("network-delay").value = Math.round(spec.delay_s * 1000);
    $("network-jitter").value = Math.round(spec.jitter_s * 1000);
    $("network-loss").value = +(spec.loss * 100).toFixed(2);
    $("network-reorder").checked = spec.reorder;
  }
  const columns = [network.downstream, network.upstream];
  for (const row of $("network-report").tBodies[0].rows) {
    [...row.cells].slice(1).forEach((cell, index) => {
      const direction = columns[index];
      const { spec, report } = direction;
      const values = {
        spec: `${Math.round(spec.delay_s * 1000)} ± ${Math.round(spec.jitter_s * 1000)} ms, ${+(spec.loss * 100).toFixed(2)} % loss${spec.reorder ? ", reordering" : ""}`,
        delivered: `${report.delivered} / ${report.sent}`,
        dropped: String(report.dropped),
        reordered: String(report.reordered),
        // Of the messages since the last change: the report's own window spans 20000 messages.
        p50: formatMs(direction.recent_delay_p50_ms),
        p99: formatMs(direction.recent_delay_p99_ms),
      };
      cell.textContent = values[cell.dataset.field];
    });
  }
}

async function pollNetwork() {
  try {
    showNetwork(await api("GET", "/v1/network"));
  } catch (error) {
    // 503: no relay between the API and its controllers.
    showNetwork(null);
  }
  setTimeout(pollNetwork, NETWORK_POLL_MS);
}

async function setNetwork(delayMs, jitterMs, lossPercent, reorder) {
  const body = { direction: "both", delay_s: delayMs / 1000, jitter_s: jitterMs / 1000, loss: lossPercent / 100, reorder };
  showNetwork(await api("PUT", "/v1/network", body, { auth: true }));
  return `network: ${delayMs} ± ${jitterMs} ms, ${lossPercent} % loss${reorder ? ", reordering" : ""}, each way`;
}

async function start() {
  $("task-spec").value = JSON.stringify(SAMPLE_TASK, null, 2);
  $("robot").addEventListener("change", (event) => chooseRobot(event.target.value));
  $("token-button").addEventListener("click", () => askToken());
  $("hold").addEventListener("click", () =>
    attempt("robot-message", async () => {
      const status = await api("POST", `/v1/robots/${dashboard.robot}/hold`, {}, { auth: true });
      return `${dashboard.robot}: ${status.mode}`;
    }),
  );
  $("resume").addEventListener("click", () =>
    attempt("robot-message", async () => {
      const status = await api("POST", `/v1/robots/${dashboard.robot}/resume`, {}, { auth: true });
      return `${dashboard.robot}: ${status.mode}`;
    }),
  );
  document.querySelectorAll("button.push").forEach((button) =>
    button.addEventListener("click", () =>
      attempt("push-message", () =>
        push(
          Number(button.dataset.axis),
          Number(button.dataset.sign) * Number($("push-force").value),
          Number($("push-duration").value),
        ),
      ),
    ),
  );
  $("impulse").addEventListener("click", () =>
    attempt("push-message", () => push(IMPULSE.axis, IMPULSE.force_N, IMPULSE.duration_s)),
  );
  $("gains").addEventListener("click", () => attempt("gains-message", sendGains));
  $("contact-send").addEventListener("click", () => attempt("contact-message", sendContactForce));
  $("network-apply").addEventListener("click", () =>
    attempt("network-message", () =>
      setNetwork(
        Number($("network-delay").value),
        Number($("network-jitter").value),
        Number($("network-loss").value),
        $("network-reorder").checked,
      ),
    ),
  );
  $("network-clear").addEventListener("click", () => attempt("network-message", () => setNetwork(0, 0, 0, false)));
  $("task-form").addEventListener("submit", (event) => {
    event.preventDefault();
    submitTask(false);
  });
  $("task-submit-activate").addEventListener("click", () => submitTask(true));

  try {
    const config = await api("GET", "/v1/config");
    if (config.meshcat_url) {
      // A loopback URL is the API's own machine: seen from another machine's browser it is
      // this page's host.
      const viewer = new URL(config.meshcat_url);
      if (["127.0.0.1", "localhost", "[::1]"].includes(viewer.hostname)) {
        viewer.hostname = location.hostname;
      }
      $("viewer").src = viewer.href;
      $("viewer").hidden = false;
      $("viewer-missing").hidden = true;
    }
  } catch (error) {
    setBadge("connection", "disconnected", `API: ${error.message}`);
  }
  await attempt("task-message", async () => {
    await loadTasks();
    return "";
  });
  pollRobots();
  pollNetwork();
  requestAnimationFrame(drawPlots);
}

start();
