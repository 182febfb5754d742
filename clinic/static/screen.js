/* The therapist's screen. Served by the REST service itself; plain JavaScript, no build step.
 *
 * Everything it does goes through the REST operations with the signed-in token, so each action
 * is allowed or refused by the service's roles, and every refusal is shown in the API's words.
 * The live plot reads the device's telemetry with the browser's EventSource, authenticated by a
 * single-use stream ticket (POST /devices/{id}/telemetry/tickets): EventSource cannot send the
 * Authorization header, and the token itself never goes into a URL.
 *
 * Memory stays flat over a long session: the live plot's points live in fixed-size typed arrays
 * (plots.js), the plot is redrawn at most once per animation frame and only when there is
 * something new to show, and nothing else grows with time. The live plot shows the first axis
 * of the model (the door's only one).
 */
(function () {
  "use strict";

  const $ = (id) => document.getElementById(id);
  const TOKEN_KEY = "rehab.screen.token";
  const DEVICE_KEY = "rehab.screen.device";
  const RATE_HZ = 50;                        // telemetry events/s asked of the server (it decimates)
  const WINDOW_S = 120;                      // the live plot holds the last two minutes of a trial
  const CAPACITY = RATE_HZ * WINDOW_S;
  const POLL_MS = 1000;                      // devices (not patient data: no audit row per poll)
  const REPORT_RATE_HZ = 20;
  const LIVE_HEIGHT = 440;                   // px: the live plot is the screen's largest thing
  const REPORT_HEIGHT = 320;
  const TERMINAL = new Set(["completed", "aborted"]);

  // ------------------------------------------------------------------ the REST client
  class ApiError extends Error {
    constructor(status, words) { super(words); this.status = status; this.words = words; }
  }

  function apiWords(json, text) {
    if (json && typeof json.detail === "string") return json.detail;
    if (json && Array.isArray(json.detail)) {
      return json.detail.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
    }
    return text || "(no detail in the answer)";
  }

  async function api(method, path, body) {
    const headers = { Authorization: `Bearer ${state.token}` };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let response;
    try {
      response = await fetch(path, { method, headers, cache: "no-store",
        body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (err) {
      throw new ApiError(0, `the service did not answer (${err.message})`);
    }
    const text = await response.text();
    let json = null;
    try { json = text ? JSON.parse(text) : null; } catch (_) { json = null; }
    if (!response.ok) throw new ApiError(response.status, apiWords(json, text));
    return json;
  }

  const path = (strings, ...values) =>
    strings.reduce((out, s, i) => out + s + (i < values.length ? encodeURIComponent(values[i]) : ""), "");

  // ------------------------------------------------------------------ messages
  function say(text, kind) {
    $("message-text").textContent = text;
    $("message").className = kind === "info" ? "info" : "";
    $("message").hidden = false;
  }

  function refused(label, err) {
    const code = err.status ? ` (${err.status})` : "";
    say(`${label} refused${code}: ${err.words}`, "error");
    if (err.status === 401 && state.token) signOut(`Signed out${code}: ${err.words}`);
  }

  /** Run an action; a refusal is shown in the API's words. Returns its result or undefined. */
  async function act(label, fn) {
    try {
      return await fn();
    } catch (err) {
      if (!(err instanceof ApiError)) throw err;
      refused(label, err);
      return undefined;
    }
  }

  // ------------------------------------------------------------------ state
  const state = {
    token: null, devices: [], deviceId: null, deviceKey: null, loopSeen: new Map(),
    sessions: [], session: null, trials: [], versions: null, profiles: new Map(),
    reportTrial: null, endedSeen: new Set(), job: null,
  };

  function selectedDevice() { return state.devices.find((d) => d.device_id === state.deviceId); }

  // ------------------------------------------------------------------ sign in / out
  async function signIn(token) {
    state.token = token.trim();
    try {
      state.devices = await api("GET", "/devices");
    } catch (err) {
      state.token = null;
      if (err instanceof ApiError && err.status === 401) sessionStorage.removeItem(TOKEN_KEY);
      $("signin").hidden = false;
      if (err instanceof ApiError) { say(`Sign in refused (${err.status}): ${err.words}`); return; }
      throw err;
    }
    sessionStorage.setItem(TOKEN_KEY, state.token);
    const id = /^rhb_([0-9a-f]{12})_/.exec(state.token);
    $("who").textContent = id ? `token ${id[1]}` : "";
    $("signin").hidden = true; $("screen").hidden = false; $("signout").hidden = false;
    $("message").hidden = true;
    $("token").value = "";
    ensurePlots();
    pollDevices();
  }

  function signOut(why) {
    closeStream();
    sessionStorage.removeItem(TOKEN_KEY);
    state.token = null; state.deviceKey = null; state.session = null;
    clearTimeout(timers.poll);
    $("signin").hidden = false; $("screen").hidden = true; $("signout").hidden = true;
    $("estop").disabled = true; $("rearm").hidden = true; $("who").textContent = "";
    if (why) say(why);
  }

  // ------------------------------------------------------------------ devices
  const timers = { poll: 0, job: 0, stream: 0 };

  async function pollDevices() {
    clearTimeout(timers.poll);
    if (!state.token) return;
    try {
      state.devices = await api("GET", "/devices");
    } catch (err) {
      if (!(err instanceof ApiError)) throw err;
      refused("Device list", err);
    }
    if (!state.token) return;
    if (!selectedDevice()) {
      const saved = sessionStorage.getItem(DEVICE_KEY);
      const pick = state.devices.find((d) => d.device_id === saved)
        || state.devices.find((d) => d.online) || state.devices[0];
      state.deviceId = pick ? pick.device_id : null;
    }
    renderDevices();
    const dev = selectedDevice();
    if (dev) {
      const key = `${dev.device_id}|${dev.state}|${dev.current_trial_id}`;
      if (key !== state.deviceKey) {
        const deviceChanged = !state.deviceKey || !state.deviceKey.startsWith(`${dev.device_id}|`);
        state.deviceKey = key;
        refreshSession(deviceChanged);
      }
      if (!live.es && !live.opening && !timers.stream) openStream(dev.device_id);
    }
    timers.poll = setTimeout(pollDevices, POLL_MS);
  }

  function loopHealth(dev) {
    const loop = dev.loop;
    if (!loop) return { text: "loop: no status yet", cls: "health-warn" };
    const bad = loop.late_cycles + loop.skipped_cycles + loop.watchdog_trips;
    const before = state.loopSeen.get(dev.device_id);
    state.loopSeen.set(dev.device_id, bad);
    const worse = before !== undefined && bad > before;
    return {
      text: `loop ${Math.round(loop.loop_rate_hz)} Hz · jitter ${loop.period_jitter_us.toFixed(0)} µs`
        + ` · late ${loop.late_cycles} · skipped ${loop.skipped_cycles} · watchdog ${loop.watchdog_trips}`,
      cls: worse || !dev.online ? "health-warn" : "health-ok",
    };
  }

  const STATE_WORDS = { idle: "Idle", running: "Trial running", fault: "FAULT",
                        protective_stop: "PROTECTIVE STOP LATCHED", unknown: "Unknown" };

  function renderDevices() {
    const box = $("devices");
    box.replaceChildren(...state.devices.map((dev) => {
      const card = document.createElement("div");
      card.className = `device s-${dev.state}${dev.online ? "" : " offline"}`
        + (dev.device_id === state.deviceId ? " selected" : "");
      card.dataset.device = dev.device_id;
      card.dataset.state = dev.state;
      const health = loopHealth(dev);
      card.append(
        el("div", "head", [el("span", dev.online ? "dot on" : "dot"), el("span", "name", dev.device_id),
                           el("span", "state", STATE_WORDS[dev.state] || dev.state)]),
        el("div", "detail", `${dev.online ? "online" : "OFFLINE"} · ${dev.kind} · `
          + (dev.current_trial_id ? `trial ${dev.current_trial_id}` : "no trial running") + " · "
          + (dev.faults.length ? `faults: ${dev.faults.join(", ")}` : "faults: none")),
        el("div", `detail ${health.cls}`, health.text));
      card.addEventListener("click", () => selectDevice(dev.device_id));
      return card;
    }));
    if (!state.devices.length) box.append(el("div", "panel", "No device has been seen on the bus."));
    const dev = selectedDevice();
    $("estop").disabled = !dev;
    $("estop").textContent = dev ? `PROTECTIVE STOP ${dev.device_id}` : "PROTECTIVE STOP";
    $("rearm").hidden = !(dev && dev.state === "protective_stop");
  }

  function selectDevice(deviceId) {
    if (deviceId === state.deviceId) return;
    state.deviceId = deviceId;
    sessionStorage.setItem(DEVICE_KEY, deviceId);
    closeStream();
    state.deviceKey = null;
    pollDevices();
  }

  function el(tag, cls, content) {
    const node = document.createElement(tag);
    if (cls) node.className = cls;
    for (const part of [].concat(content ?? [])) node.append(part);
    return node;
  }

  // ------------------------------------------------------------------ session and trials
  async function refreshSession(reloadList) {
    if (reloadList || !state.session) {
      const all = await act("Session list", () => api("GET", "/sessions?limit=1000"));
      if (all) {
        state.sessions = all.filter((s) => s.device_id === state.deviceId && !TERMINAL.has(s.state))
          .reverse();
        if (!state.sessions.some((s) => state.session && s.session_id === state.session.session_id)) {
          state.session = state.sessions[0] || null;
          state.versions = null;
        }
      }
    }
    if (state.session) {
      const sid = state.session.session_id;
      const [session, trials] = await Promise.all([
        act("Session", () => api("GET", path`/sessions/${sid}`)),
        act("Trials", () => api("GET", path`/sessions/${sid}/trials`))]);
      if (session) {
        state.session = session;
        state.sessions = state.sessions.map((x) => (x.session_id === sid ? session : x));
      }
      if (trials) state.trials = trials;
    } else {
      state.trials = [];
    }
    if (state.session && !state.versions) await loadVersions();
    if (state.session) {  // ask for the band before a trial starts, while the learner is idle
      bandOf(state.session.task, bandVersion(null))
        .then((band) => { if (!live.plot.buf.n && band) setBand(band); })  // the next trial's band
        .catch((err) => refused("Model profile", err));
    }
    renderSession();
    renderTrials();
    reportNewlyEnded();
    if (state.session && state.session.state === "training" && !state.job) watchTraining();
  }

  async function loadVersions() {
    const task = state.session.task;
    const list = await act("Model versions", () => api("GET", path`/models/${task}/versions`));
    state.versions = list || { task, current: null, versions: [] };
    const select = $("model-select");
    select.replaceChildren(el("option", "", "current version of the task"),
      ...state.versions.versions.map((v) => {
        const option = el("option", "", `${v.version_id.slice(0, 12)}${v.current ? " (current)" : ""}`);
        option.value = v.version_id;
        return option;
      }));
    select.firstChild.value = "current";
  }

  function renderSession() {
    const select = $("session-select");
    select.replaceChildren(...state.sessions.map((s) => {
      const option = el("option", "", `${s.session_id} · ${s.task} · ${s.patient_id} · ${s.state}`);
      option.value = s.session_id;
      return option;
    }));
    if (!state.sessions.length) select.append(el("option", "", "no open session on this device"));
    const s = state.session;
    if (s) select.value = s.session_id;
    $("session-state").replaceChildren(...(s ? [
      "State ", el("b", "", s.state), ` · ${s.task} · patient ${s.patient_id} · therapist ${s.therapist_id}`,
      el("br"), `model ${s.model_version ? s.model_version.slice(0, 12) : "none yet"}`,
      ` · allowed: ${s.allowed_actions.join(", ") || "nothing"}`,
      ...(s.last_error ? [el("br"), `last error: ${s.last_error}`] : [])] : ["Create or choose a session."]));
  }

  const fmt = (v, digits, scale = 1, unit = "") =>
    (typeof v === "number" && isFinite(v)) ? `${(v * scale).toFixed(digits)}${unit}` : "–";

  function renderTrials() {
    const body = $("trials").tBodies[0];
    body.replaceChildren(...state.trials.map((t) => {
      const m = t.metrics || {};
      const row = el("tr", "selectable" + (state.reportTrial === t.trial_id ? " chosen" : ""));
      row.dataset.trial = t.trial_id;
      const cells = [
        String(t.seq), t.kind, [el("span", `status-${t.status}`, t.status), t.reason ? ` (${t.reason})` : ""],
        t.person, t.assist ? `on · ${t.controller || ""}` : "off",
        fmt(m.in_band_fraction, 0, 100, " %"), fmt(m.force_rmse_n, 2, 1, " N"),
        fmt(m.mean_assist_n, 2, 1, " N"), fmt(m.peak_assist_n, 2, 1, " N"),
        fmt(m.patient_share, 0, 100, " %"), fmt(m.completion_time_s ?? m.duration_s, 1, 1, " s"),
        fmt(m.score, 2)];
      row.append(...cells.map((c, i) => el("td", i >= 5 ? "num" : "", c)));
      row.addEventListener("click", () => showReport(t));
      return row;
    }));
  }

  const pct = (v) => fmt(v, 0, 100, " %"), newtons = (v) => fmt(v, 2, 1, " N");
  const MEASURES = [
    ["completed", "completed", (v) => (v ? "yes" : "no")], ["end_reason", "ended by", String],
    ["in_band_fraction", "in band", pct], ["force_rmse_n", "force RMSE", newtons],
    ["patient_in_band_fraction", "patient in band", pct],
    ["patient_force_rmse_n", "patient force RMSE", newtons],
    ["mean_assist_n", "mean assist", newtons], ["peak_assist_n", "peak assist", newtons],
    ["patient_share", "patient share", pct], ["completion_time_s", "time", (v) => fmt(v, 1, 1, " s")],
    ["score", "score", (v) => fmt(v, 2)], ["n_samples", "samples", String]];

  /** The trial's measures as a line a therapist reads: named, with units, known ones only. */
  function reportMeasures(trial) {
    const m = trial.metrics || {};
    const parts = MEASURES.filter(([key]) => m[key] !== undefined && m[key] !== null)
      .map(([key, label, show]) => `${label} ${show(m[key])}`);
    if (trial.kind === "demonstration" && trial.recording_accepted !== null) {
      parts.push(trial.recording_accepted ? "recording kept"
        : `recording refused: ${trial.recording_reason || "no reason given"}`);
    }
    return parts.join(" · ");
  }

  function reportNewlyEnded() {
    const ended = state.trials.filter((t) => t.status !== "running");
    const fresh = ended.filter((t) => !state.endedSeen.has(t.trial_id));
    ended.forEach((t) => state.endedSeen.add(t.trial_id));
    const latest = fresh[fresh.length - 1];
    if (latest) showReport(latest);
  }

  // ------------------------------------------------------------------ actions
  function needSession(label) {
    if (state.session) return true;
    say(`${label}: create or choose a session first.`);
    return false;
  }

  async function afterAction(message) {
    if (message) say(message, "info");
    await pollDevices();
    await refreshSession(false);
  }

  const actions = {
    async estop() {
      const dev = selectedDevice();
      if (!dev) return;
      const out = await act("Protective stop", () =>
        api("POST", path`/devices/${dev.device_id}/protective-stop`));
      if (out) await afterAction(`Protective stop: ${dev.device_id} is ${STATE_WORDS[out.state] || out.state}.`);
    },
    async rearm() {
      const dev = selectedDevice();
      if (!dev) return;
      const out = await act("Re-arm", () => api("POST", path`/devices/${dev.device_id}/rearm`));
      if (out) await afterAction(`Re-armed: ${dev.device_id} is ${out.state}.`);
    },
    async startDemo() {
      if (!needSession("Start demonstration")) return;
      const sid = state.session.session_id;
      const out = await act("Start demonstration", () =>
        api("POST", path`/sessions/${sid}/demonstrations`, {}));
      if (out) await afterAction(`Demonstration ${out.seq} started (trial ${out.trial_id}).`);
    },
    async startRepro() {
      if (!needSession("Start reproduction")) return;
      const sid = state.session.session_id;
      const body = { person: $("repro-person").value, assist: $("repro-assist").checked,
                     controller: $("repro-controller").value };
      const out = await act("Start reproduction", () =>
        api("POST", path`/sessions/${sid}/reproductions`, body));
      if (out) await afterAction(`Reproduction ${out.seq} started (trial ${out.trial_id}).`);
    },
    async stopTrial() {
      const running = state.trials.find((t) => t.status === "running");
      const dev = selectedDevice();
      const trialId = running ? running.trial_id : dev && dev.current_trial_id;
      if (!trialId) { say("Stop trial: no trial is running."); return; }
      const out = await act("Stop trial", () => api("POST", path`/trials/${trialId}/stop`));
      if (out) await afterAction(`Stop requested for trial ${trialId}.`);
    },
    async train() {
      if (!needSession("Train")) return;
      const sid = state.session.session_id;
      const job = await act("Train", () =>
        api("POST", path`/sessions/${sid}/train`, { promote: $("train-promote").checked }));
      if (job) { state.job = job; watchTraining(); await afterAction(`Training job ${job.job_id} queued.`); }
    },
    async adopt() {
      if (!needSession("Adopt model")) return;
      const sid = state.session.session_id;
      const out = await act("Adopt model", () =>
        api("POST", path`/sessions/${sid}/model`, { version_id: $("model-select").value }));
      if (out) { state.versions = null; await afterAction(`Session uses model ${out.model_version.slice(0, 12)}.`); }
    },
    async complete() {
      if (!needSession("Complete session")) return;
      const sid = state.session.session_id;
      const out = await act("Complete session", () => api("POST", path`/sessions/${sid}/complete`));
      if (out) { state.session = null; await afterAction(`Session ${sid} completed.`); await refreshSession(true); }
    },
    async createSession() {
      const patient = $("new-patient").value.trim() || "P-001";
      const therapist = $("new-therapist").value.trim() || "T-001";
      if (!state.deviceId) { say("Create session: no device to run it on."); return; }
      if (!(await act("Register patient", () => api("POST", "/patients", { patient_id: patient })))) return;
      if (!(await act("Register therapist", () => api("POST", "/therapists", { therapist_id: therapist })))) return;
      const out = await act("Create session", () => api("POST", "/sessions", {
        task: $("new-task").value, patient_id: patient, therapist_id: therapist, device_id: state.deviceId }));
      if (!out) return;
      state.session = out; state.versions = null;
      $("new-session").open = false;
      await refreshSession(true);
      say(`Session ${out.session_id} created.`, "info");
    },
  };

  async function watchTraining() {
    clearTimeout(timers.job);
    if (state.job) {
      const job = await act("Training job", () => api("GET", path`/jobs/${state.job.job_id}`));
      if (!job) { state.job = null; return; }
      state.job = job;
      $("job-line").textContent = `Training ${job.job_id}: ${job.state} ${Math.round(job.progress * 100)} %`;
      if (job.state === "failed") say(`Training failed: ${job.error}`);
      if (job.state === "succeeded" || job.state === "failed") {
        state.job = null; state.versions = null;
        await refreshSession(false);
        return;
      }
    } else {
      await refreshSession(false);
      if (!state.session || state.session.state !== "training") return;
    }
    timers.job = setTimeout(watchTraining, 1000);
  }

  // ------------------------------------------------------------------ the band of a model
  /** The band of ``version`` (or the task's current one): {version, axis, t, lo, mid, hi}
   * (Float64Array), or null when there is no model. Rejects with the API's refusal; the next
   * call asks again. Asked once per version (the learner computes it). */
  function bandOf(task, version) {
    const id = version || (state.versions && state.versions.current);
    if (!id) return Promise.resolve(null);
    const key = `${task}/${id}`;
    if (!state.profiles.has(key)) {
      if (state.profiles.size >= 16) state.profiles.clear();
      const pending = api("GET", path`/models/${task}/versions/${id}/profile`).then((p) => {
        const n = p.time_s.length;
        const band = { version: id, axis: p.axes[0] ?? 0, t: Float64Array.from(p.time_s),
                       lo: new Float64Array(n), mid: new Float64Array(n), hi: new Float64Array(n) };
        for (let i = 0; i < n; i++) {
          band.mid[i] = p.mean_n[i][0];
          band.lo[i] = p.mean_n[i][0] - 2 * p.std_n[i][0];
          band.hi[i] = p.mean_n[i][0] + 2 * p.std_n[i][0];
        }
        return band;
      });
      pending.catch(() => { if (state.profiles.get(key) === pending) state.profiles.delete(key); });
      state.profiles.set(key, pending);
    }
    return state.profiles.get(key);
  }

  /** The version whose band goes with ``trial`` (or with the session's next trial). */
  function bandVersion(trial) {
    return (trial && trial.model_version) || (state.session && state.session.model_version);
  }

  // ------------------------------------------------------------------ plots
  const live = {
    es: null, opening: false, deviceId: null, retryMs: 1000, trial: null, idle: true, axis: 0,
    events: 0, t0: null, plot: null,
  };
  let report = null;

  function ensurePlots() {
    if (live.plot || typeof uPlot === "undefined") return;
    live.plot = new RehabPlots.LivePlot($("live-plot"), { capacity: CAPACITY, height: LIVE_HEIGHT });
    window.addEventListener("resize", () => { live.plot.resize(); if (report) report.resize(); });
  }

  function setBand(band) {
    live.axis = band ? band.axis : 0;
    live.plot.setBand(band);
    setText("band-note", band ? `model ${band.version.slice(0, 12)}`
      : "no model yet: the band appears once a model is trained or adopted");
  }

  async function onNewTrial(trial) {
    const s = state.session;
    live.t0 = null;
    live.plot.reset((s && s.parameters && s.parameters.duration_s) || 16);
    setBand(null);
    await refreshSession(false);
    if (state.session && !state.versions) await loadVersions();
    const task = state.session ? state.session.task : "door";
    const version = bandVersion(state.trials.find((t) => t.status === "running"));
    for (let attempt = 1; live.trial === trial; attempt++) {
      try {
        const band = await bandOf(task, version);
        if (live.trial === trial) setBand(band);
        if (attempt > 1 && $("message-text").textContent.startsWith("Model profile refused")) {
          say("Model profile: the band came on a later try.", "info");
        }
        return;
      } catch (err) {
        if (!(err instanceof ApiError)) throw err;
        refused("Model profile", err);
        if (attempt === 5) return;
        await new Promise((resolve) => setTimeout(resolve, 2000));
      }
    }
  }

  /** Set a text only when it changes: a write per sample would lay the page out 50 times/s. */
  function setText(id, text) {
    const node = $(id);
    if (node.textContent !== text) node.textContent = text;
  }

  /** One telemetry sample (the server's JSON state) into the live plot. */
  function ingest(sample) {
    live.events += 1;
    const trial = sample.device_trial_id;
    if (trial === 0) {                              // the device is idle: keep the last trial
      live.idle = true;
      setText("live-state", live.plot.buf.n ? "— last trial" : "— no trial running");
      return;
    }
    if (trial !== live.trial || live.idle) {        // (a restarted device numbers from 1 again)
      live.idle = false;
      live.trial = trial;
      onNewTrial(trial);
    }
    setText("live-state", `— trial running${trial ? ` (device trial ${trial})` : ""}`);
    if (live.t0 === null) live.t0 = sample.stamp_ns;
    const x = typeof sample.trial_time_s === "number" ? sample.trial_time_s : (sample.stamp_ns - live.t0) / 1e9;
    const a = live.axis;
    live.plot.push(x, (sample.force_n && sample.force_n[a]) ?? 0,
                   (sample.assist_force_n && sample.assist_force_n[a]) ?? 0);
  }

  async function showReport(trial) {
    state.reportTrial = trial.trial_id;
    renderTrials();
    $("report-title").textContent = `Report — trial ${trial.seq} (${trial.kind}, ${trial.status})`;
    const measures = reportMeasures(trial);
    $("report-note").textContent = measures || "no measures";
    if (report) { report.destroy(); report = null; }
    if (trial.status === "running") return;
    let samples;
    try {
      samples = await api("GET", `${path`/trials/${trial.trial_id}/samples`}?rate_hz=${REPORT_RATE_HZ}`);
    } catch (err) {
      if (!(err instanceof ApiError)) throw err;
      $("report-note").textContent = `${measures} — figure unavailable (${err.status}): ${err.words}`;
      return;
    }
    if (state.reportTrial !== trial.trial_id) return;
    const task = state.session ? state.session.task : "door";
    let band = null;
    try {
      band = await bandOf(task, bandVersion(trial));
    } catch (err) {
      if (!(err instanceof ApiError)) throw err;
      $("report-note").textContent += ` — band unavailable (${err.status}): ${err.words}`;
    }
    if (state.reportTrial !== trial.trial_id) return;
    if (report) report.destroy();
    report = RehabPlots.reportPlot($("report-plot"), REPORT_HEIGHT, samples, band, band ? band.axis : 0);
  }

  // ------------------------------------------------------------------ the live stream
  async function openStream(deviceId) {
    closeStream();
    live.deviceId = deviceId;
    live.opening = true;
    let ticket;
    try {
      ticket = await api("POST", path`/devices/${deviceId}/telemetry/tickets`);
    } catch (err) {
      live.opening = false;
      if (!(err instanceof ApiError)) throw err;
      refused("Live stream", err);
      retryStream();
      return;
    }
    live.opening = false;
    if (live.deviceId !== deviceId || !state.token) return;
    const es = new EventSource(`${ticket.url}&rate_hz=${RATE_HZ}`);
    live.es = es;
    es.addEventListener("state", (ev) => { live.retryMs = 1000; ingest(JSON.parse(ev.data)); });
    es.addEventListener("end", () => { closeStream(); retryStream(); });
    // A ticket opens one stream: never let EventSource reconnect with a used one.
    es.onerror = () => { closeStream(); setText("live-state", "— stream lost, reconnecting"); retryStream(); };
  }

  function retryStream() {
    clearTimeout(timers.stream);
    timers.stream = setTimeout(() => { timers.stream = 0; if (state.token && state.deviceId) openStream(state.deviceId); },
      live.retryMs);
    live.retryMs = Math.min(live.retryMs * 2, 10000);
  }

  function closeStream() {
    clearTimeout(timers.stream);
    timers.stream = 0;
    if (live.es) { live.es.close(); live.es = null; }
  }

  // ------------------------------------------------------------------ wiring
  const on = (id, fn) => $(id).addEventListener("click", () => { fn(); });
  $("signin-form").addEventListener("submit", (ev) => { ev.preventDefault(); signIn($("token").value); });
  $("signout").addEventListener("click", () => signOut("Signed out."));
  $("message-close").addEventListener("click", () => { $("message").hidden = true; });
  on("estop", actions.estop);
  on("rearm", actions.rearm);
  on("start-demo", actions.startDemo);
  on("start-repro", actions.startRepro);
  on("stop-trial", actions.stopTrial);
  on("train", actions.train);
  on("adopt", actions.adopt);
  on("complete", actions.complete);
  on("create-session", actions.createSession);
  $("session-select").addEventListener("change", (ev) => {
    state.session = state.sessions.find((s) => s.session_id === ev.target.value) || null;
    state.versions = null;
    refreshSession(false);
  });
  // The page going away closes its stream at once, so the server frees the token's slot.
  window.addEventListener("pagehide", closeStream);

  /** What the page is doing, for a glance from the console or a browser test. */
  window.rehabScreen = {
    stats: () => ({ ...live.plot.stats(), events: live.events, trial: live.trial,
                    streaming: !!live.es }),
    ingest,
  };

  const saved = sessionStorage.getItem(TOKEN_KEY);
  if (saved) {  // this tab signed in before (a reload): no sign-in form while that is checked
    $("signin").hidden = true;
    signIn(saved);
  }
})();
