// Teach and learn: record the end effector as demonstration strokes while the arm is moved (the
// Teleoperate pad, a push), learn a stable DS from them in the API's learning worker, show its
// certificate, metrics and figure, and run it on the arm. The routes are docs/learning.md's
// "Over REST". Uses app.js's `api`, `dashboard`, `attempt`, `say` and `loadTasks`.
"use strict";

(() => {
  const RECORDING_POLL_MS = 500;
  const JOB_POLL_MS = 400;
  const $ = (id) => document.getElementById(id);

  const teach = {
    set: null, // the summary of the set strokes join (null: the next stroke makes one)
    recording: false,
    samples: 0, // of the recording under way
    job: null, // the latest learning job, as the API answered
  };
  window.pdsTeach = teach;

  const robotPath = () => `/v1/robots/${encodeURIComponent(dashboard.robot)}/recording`;

  function showSet() {
    $("teach-set").textContent = teach.set
      ? `set “${teach.set.name}”: ${teach.set.strokes} stroke${teach.set.strokes === 1 ? "" : "s"}, ` +
        `${teach.set.samples} samples`
      : "no strokes yet";
    $("learn-start").disabled = !teach.set || teach.recording;
  }

  function showButtons() {
    $("teach-record").disabled = teach.recording;
    $("teach-stop").disabled = !teach.recording;
    $("teach-discard").disabled = !teach.recording;
    $("teach-new").disabled = teach.recording;
    showSet();
  }

  async function record() {
    if (!dashboard.robot) throw new Error("no robot selected");
    const which = teach.set ? { set_id: teach.set.id } : { name: $("teach-name").value.trim() };
    await api("POST", robotPath(), which, { auth: true });
    teach.recording = true;
    teach.samples = 0;
    showButtons();
    pollRecording();
    return `recording ${dashboard.robot}'s end effector: move the arm, then stop`;
  }

  async function pollRecording() {
    while (teach.recording) {
      try {
        const found = await api("GET", robotPath());
        teach.samples = found.samples;
        say("teach-message", `recording: ${found.samples} samples, ${found.seconds.toFixed(1)} s` +
          (found.ended ? ` (${found.ended})` : ""));
      } catch (error) {
        if (error.status === 404) break; // stopped meanwhile
      }
      await new Promise((resolve) => setTimeout(resolve, RECORDING_POLL_MS));
    }
  }

  async function stop(keep) {
    teach.recording = false;
    showButtons();
    if (!keep) {
      await api("DELETE", robotPath(), undefined, { auth: true });
      return "discarded";
    }
    teach.set = await api("POST", `${robotPath()}/stop`, {}, { auth: true });
    showSet();
    return `kept: stroke ${teach.set.strokes} of “${teach.set.name}”`;
  }

  function describeReport(report) {
    const certificate = report.certificate;
    const metrics = report.metrics;
    $("learn-certificate").textContent =
      `${certificate.kind} ${certificate.holds ? "holds" : "FAILS"} (${certificate.solver} ` +
      `${certificate.solver_status}), K = ${report.components}`;
    const dtw = metrics.dtw_mean.reduce((a, b) => a + b, 0) / metrics.dtw_mean.length;
    $("learn-metrics").textContent =
      `velocity RMSE ${(1000 * metrics.velocity_rmse).toFixed(1)} mm/s, DTW ${(1000 * dtw).toFixed(1)} mm, ` +
      `${metrics.rollouts_reach ? "every rollout reaches x*" : "NOT every rollout reaches x*"}, ` +
      `learned in ${report.timing_s.learn.toFixed(2)} s`;
  }

  async function learn() {
    const method = $("learn-method").value;
    teach.job = await api(
      "POST",
      "/v1/learning/jobs",
      { demonstrations: teach.set.id, method, task_name: `${teach.set.name} (${method})` },
      { auth: true },
    );
    $("learn-run").disabled = true;
    $("learn-figure").hidden = true;
    $("learn-certificate").textContent = "–";
    $("learn-metrics").textContent = "–";
    $("learn-cancel").disabled = false;
    while (["queued", "running"].includes(teach.job.state)) {
      $("learn-progress").value = teach.job.progress;
      $("learn-stage").textContent = teach.job.stage;
      await new Promise((resolve) => setTimeout(resolve, JOB_POLL_MS));
      teach.job = await api("GET", `/v1/learning/jobs/${teach.job.id}`);
    }
    $("learn-cancel").disabled = true;
    $("learn-progress").value = teach.job.progress;
    $("learn-stage").textContent = teach.job.state;
    if (teach.job.state !== "succeeded") {
      throw new Error(`${teach.job.state}: ${teach.job.detail}`);
    }
    describeReport(teach.job.report);
    $("learn-figure").src = `/v1/learning/jobs/${teach.job.id}/figure`;
    $("learn-figure").hidden = false;
    $("learn-run").disabled = false;
    await loadTasks();
    return `learned: task “${teach.set.name} (${method})” is stored`;
  }

  async function cancel() {
    if (!teach.job) return "";
    const job = await api("POST", `/v1/learning/jobs/${teach.job.id}/cancel`, {}, { auth: true });
    return `learning ${job.state}`;
  }

  async function run() {
    const status = await api(
      "PUT",
      `/v1/robots/${encodeURIComponent(dashboard.robot)}/task`,
      { task_id: teach.job.task_id },
      { auth: true },
    );
    return `${dashboard.robot} runs ${status.task}`;
  }

  document.addEventListener("DOMContentLoaded", () => {
    $("teach-record").addEventListener("click", () => attempt("teach-message", record));
    $("teach-stop").addEventListener("click", () => attempt("teach-message", () => stop(true)));
    $("teach-discard").addEventListener("click", () => attempt("teach-message", () => stop(false)));
    $("teach-new").addEventListener("click", () => {
      teach.set = null;
      showSet();
      say("teach-message", "the next stroke starts a new set");
    });
    $("learn-start").addEventListener("click", () => attempt("teach-message", learn));
    $("learn-cancel").addEventListener("click", () => attempt("teach-message", cancel));
    $("learn-run").addEventListener("click", () => attempt("teach-message", run));
    showButtons();
  });
})();
