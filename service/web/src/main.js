// The meshgen web page: submit (editor, gallery, live validation, upload), watch (job list,
// live progress, cancel), inspect (3-D viewer), quality (histogram, key figures), download.

import { api, apiKey, setApiKey } from "./api.js";
import { GALLERY } from "./gallery.js";
import { drawHistogram } from "./histogram.js";
import { QUALITY_FULL_DEG, rampCss, tagColor, Viewer } from "./viewer.js";

const $ = (sel) => document.querySelector(sel);
const config = JSON.parse(document.querySelector('meta[name="meshgen-config"]').content || "{}");
const FORMATS = config.formats || ["vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl"];
const POLL_MS = 500;
const LIST_MS = 2000;

const state = {
  selected: null, // id of the job shown in the detail panel
  job: null, // its last resource
  pollTimer: null,
  validateTimer: null,
  validateSeq: 0,
  report: null,
  loadedResults: null,
  progressSeen: [],
};

let viewer = null;

// --- text helpers ----------------------------------------------------------------------------

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

function fmtNum(v, digits = 3) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "boolean") return v ? "yes" : "no";
  if (typeof v !== "number") return String(v);
  if (Number.isInteger(v)) return v.toLocaleString("en");
  return Number(v.toPrecision(digits)).toLocaleString("en", { maximumSignificantDigits: digits });
}

function fmtTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" });
}

function duration(job) {
  const run = job.timings?.run_s;
  if (run !== null && run !== undefined) return `${run.toFixed(1)} s`;
  if (job.started_at) return `${((Date.now() - Date.parse(job.started_at)) / 1000).toFixed(0)} s…`;
  return "–";
}

function pathId(path) {
  return `err-${path.replace(/[^A-Za-z0-9]+/g, "-")}`;
}

// --- the editor and its form fields ----------------------------------------------------------

const FIELDS = [
  { id: "f-h", path: ["sizing", "h"], kind: "number" },
  { id: "f-seed", path: ["options", "seed"], kind: "int" },
  { id: "f-max-iterations", path: ["options", "max_iterations"], kind: "int" },
  { id: "f-optimize", path: ["options", "optimize"], kind: "bool", fallback: true },
];

function parseEditor() {
  try {
    const doc = JSON.parse($("#editor").value);
    return doc && typeof doc === "object" && !Array.isArray(doc) ? doc : null;
  } catch {
    return null;
  }
}

function getIn(doc, path) {
  return path.reduce((o, k) => (o && typeof o === "object" ? o[k] : undefined), doc);
}

function setIn(doc, path, value) {
  let o = doc;
  for (const k of path.slice(0, -1)) {
    if (!o[k] || typeof o[k] !== "object") o[k] = {};
    o = o[k];
  }
  const last = path[path.length - 1];
  if (value === undefined) delete o[last];
  else o[last] = value;
}

function fieldsFromEditor() {
  const doc = parseEditor();
  if (!doc) return;
  for (const f of FIELDS) {
    const input = $(`#${f.id}`);
    const v = getIn(doc, f.path);
    if (f.kind === "bool") input.checked = v === undefined ? f.fallback : Boolean(v);
    else input.value = v === undefined || v === null ? "" : String(v);
  }
  const outputs = getIn(doc, ["outputs"]) || ["vtu"];
  for (const box of document.querySelectorAll("#f-outputs input")) {
    box.checked = outputs.includes(box.value);
  }
}

function editorFromFields() {
  const doc = parseEditor();
  if (!doc) return;
  for (const f of FIELDS) {
    const input = $(`#${f.id}`);
    let v;
    if (f.kind === "bool") v = input.checked === f.fallback && getIn(doc, f.path) === undefined ? undefined : input.checked;
    else if (input.value.trim() === "") v = undefined;
    else v = f.kind === "int" ? Math.trunc(Number(input.value)) : Number(input.value);
    setIn(doc, f.path, v);
  }
  const outputs = [...document.querySelectorAll("#f-outputs input:checked")].map((b) => b.value);
  doc.outputs = outputs;
  $("#editor").value = JSON.stringify(doc, null, 1);
  scheduleValidate();
}

function loadExample(id) {
  const item = GALLERY.find((g) => g.id === id);
  if (!item) return;
  $("#editor").value = JSON.stringify(item.job, null, 1);
  fieldsFromEditor();
  scheduleValidate(0);
}

function clearErrors() {
  $("#editor-errors").replaceChildren();
  $("#editor").classList.remove("invalid");
  for (const span of document.querySelectorAll(".field-error")) span.textContent = "";
}

/** Show a problem's errors: each next to its form field when there is one, all in the list. */
function showErrors(err, target = "#editor-errors") {
  clearErrors();
  const box = $(target);
  const list = el("ul");
  const errors = err.errors?.length ? err.errors : [{ path: "", message: err.message }];
  for (const e of errors) {
    const field = e.path ? document.getElementById(pathId(e.path)) : null;
    if (field) field.textContent = e.message;
    list.append(el("li", {}, e.path ? el("code", { text: e.path }) : "", e.path ? `: ${e.message}` : e.message));
  }
  box.append(el("div", { text: err.message }), list);
  $("#editor").classList.add("invalid");
}

function scheduleValidate(delay = 400) {
  clearTimeout(state.validateTimer);
  state.validateTimer = setTimeout(validateNow, delay);
}

async function validateNow() {
  const seq = ++state.validateSeq;
  const text = $("#editor").value;
  const est = $("#estimate");
  let doc = null;
  try {
    doc = JSON.parse(text);
  } catch (e) {
    showErrors({ message: "not valid JSON", errors: [{ path: "$", message: e.message }] });
    est.textContent = "";
    est.className = "estimate";
    return false;
  }
  if (doc === null) return false;
  try {
    const out = await api.validate(text);
    if (seq !== state.validateSeq) return true;
    clearErrors();
    const e = out.estimate;
    est.textContent = `Valid. About ${fmtNum(e.vertices)} vertices (cap ${fmtNum(e.max_vertices)}), volume ${fmtNum(e.volume)}.`;
    est.className = "estimate status ok";
    return true;
  } catch (err) {
    if (seq !== state.validateSeq) return false;
    est.textContent = "";
    est.className = "estimate";
    if (err.status === 401) keyNeeded(err);
    showErrors(err);
    return false;
  }
}

async function submitJob() {
  const status = $("#submit-status");
  status.textContent = "";
  if (!(await validateNow())) {
    status.textContent = "Fix the job description first.";
    status.className = "status bad";
    return;
  }
  try {
    const job = await api.submit($("#editor").value);
    status.textContent = `Submitted ${job.id}.`;
    status.className = "status ok";
    await refreshList();
    selectJob(job.id);
  } catch (err) {
    if (err.status === 401) keyNeeded(err);
    showErrors(err);
    status.textContent = err.message;
    status.className = "status bad";
  }
}

// --- upload ----------------------------------------------------------------------------------

async function uploadFile(file) {
  const status = $("#upload-status");
  const ext = (file.name.split(".").pop() || "").toLowerCase();
  const types = config.upload_types || ["stl", "obj", "ply", "off", "xyz", "json"];
  if (!types.includes(ext)) {
    status.textContent = `${file.name}: type .${ext} is not one of ${types.join(", ")}.`;
    status.className = "status bad";
    return;
  }
  const limit = config.max_upload_bytes || 64 * 1024 * 1024;
  if (file.size > limit) {
    status.textContent = `${file.name} is ${fmtNum(file.size)} bytes; this server takes at most ${fmtNum(limit)}.`;
    status.className = "status bad";
    return;
  }
  status.textContent = `Uploading ${file.name}…`;
  status.className = "status";
  try {
    const up = await api.upload(file);
    const doc = parseEditor() || { version: 1, sizing: { h: 0.1 }, outputs: ["vtu"] };
    doc.version = doc.version || 1;
    doc.domain = { type: "file", upload: up.id, name: file.name.replace(/\.[^.]+$/, "") };
    $("#editor").value = JSON.stringify(doc, null, 1);
    fieldsFromEditor();
    status.textContent = `Uploaded ${file.name} (${fmtNum(up.size)} bytes) as ${up.id}; the job's domain now uses it.`;
    status.className = "status ok";
    scheduleValidate(0);
  } catch (err) {
    if (err.status === 401) keyNeeded(err);
    status.textContent = `Upload failed: ${err.message}`;
    status.className = "status bad";
  }
}

// --- jobs list and the selected job ----------------------------------------------------------

async function refreshList() {
  let out;
  try {
    out = await api.list();
  } catch (err) {
    if (err.status === 401) keyNeeded(err);
    return;
  }
  const body = $("#job-table tbody");
  body.replaceChildren();
  for (const job of out.jobs) {
    const open = el("button", { type: "button", text: job.id.slice(0, 12), title: job.id, "aria-label": `Show job ${job.id}` });
    open.addEventListener("click", () => selectJob(job.id));
    const row = el(
      "tr",
      { "data-id": job.id, class: job.id === state.selected ? "selected" : "" },
      el("td", {}, open),
      el("td", { class: `state state-${job.state}`, text: job.state }),
      el("td", { text: fmtTime(job.created_at) }),
      el("td", { text: duration(job) }),
    );
    body.append(row);
  }
  $("#jobs-empty").hidden = out.jobs.length > 0;
}

function selectJob(id) {
  state.selected = id;
  state.job = null;
  state.loadedResults = null;
  state.progressSeen = [];
  $("#detail").hidden = false;
  $("#results").hidden = true;
  $("#d-id").textContent = id;
  $("#d-error").replaceChildren();
  for (const row of document.querySelectorAll("#job-table tr[data-id]")) {
    row.classList.toggle("selected", row.dataset.id === id);
  }
  if (viewer) viewer.clear();
  pollJob();
}

async function pollJob() {
  clearTimeout(state.pollTimer);
  const id = state.selected;
  if (!id) return;
  let job;
  try {
    job = await api.job(id);
  } catch (err) {
    $("#d-error").textContent = err.message;
    state.pollTimer = setTimeout(pollJob, LIST_MS);
    return;
  }
  if (id !== state.selected) return;
  const before = state.job;
  state.job = job;
  showProgress(job);
  if (before && before.state !== job.state) refreshList();
  if (job.state === "succeeded" && state.loadedResults !== id) {
    state.loadedResults = id;
    loadResults(job);
  }
  if (!job.done) state.pollTimer = setTimeout(pollJob, POLL_MS);
}

function showProgress(job) {
  const st = $("#d-state");
  st.textContent = job.state;
  st.className = `state state-${job.state}`;
  const p = job.progress || {};
  const fraction = job.state === "succeeded" ? 1 : Number(p.fraction || 0);
  $("#d-progress").value = fraction;
  $("#d-percent").textContent = `${(100 * fraction).toFixed(0)} %`;
  const parts = [];
  if (p.stage) parts.push(`stage ${p.stage}`);
  if (p.iteration !== undefined && p.iteration !== null) {
    parts.push(`iteration ${p.iteration}${p.total ? ` of ${p.total}` : ""}`);
  }
  if (p.min_dihedral !== undefined && p.min_dihedral !== null) {
    parts.push(`min. dihedral ${Number(p.min_dihedral).toFixed(1)}°`);
  }
  if (job.state === "queued") parts.push("waiting for a worker");
  $("#d-progress-text").textContent = parts.join(" · ");
  if (p.fraction !== undefined) state.progressSeen.push(Number(p.fraction));
  $("#d-progress").dataset.updates = String(state.progressSeen.length);
  const cancel = $("#cancel-btn");
  cancel.disabled = job.done || job.cancel_requested;
  cancel.textContent = job.cancel_requested && !job.done ? "Canceling…" : "Cancel";
  const errBox = $("#d-error");
  errBox.replaceChildren();
  if (job.error) {
    const list = el("ul");
    for (const e of job.error.errors || []) {
      list.append(el("li", {}, el("code", { text: e.path }), `: ${e.message}`));
    }
    errBox.append(el("div", { text: `${job.error.code}: ${job.error.message}` }), list);
  }
}

async function cancelJob() {
  if (!state.selected) return;
  try {
    const job = await api.cancel(state.selected);
    showProgress(job);
    pollJob();
  } catch (err) {
    $("#d-error").textContent = err.message;
  }
}

// --- results: viewer, quality, downloads -----------------------------------------------------

async function loadResults(job) {
  $("#results").hidden = false;
  const note = $("#viewer-note");
  note.textContent = "Loading the mesh…";
  if (!viewer) viewer = new Viewer($("#viewer"));
  const [surface, volume, report] = await Promise.all([
    api.surface(job.id),
    api.volume(job.id).catch(() => null),
    api.report(job.id),
  ]);
  if (job.id !== state.selected) return;
  state.surface = surface;
  viewer.setMesh(surface, volume);
  viewer.setColorBy($("#color-by").value);
  viewer.setEdges($("#show-edges").checked);
  viewer.setClip(clipOptions());
  note.textContent = volume
    ? `${fmtNum(surface.tags.length)} boundary triangles. Drag to rotate, wheel to zoom.`
    : `${fmtNum(surface.tags.length)} boundary triangles. This mesh is too large for the clipping plane's tets.`;
  $("#clip-on").disabled = false;
  legend();
  state.report = report;
  drawQuality();
  reportTable(report);
  downloads(job);
}

function clipOptions() {
  return { on: $("#clip-on").checked, axis: $("#clip-axis").value, t: Number($("#clip-pos").value) };
}

function legend() {
  const list = $("#legend");
  list.replaceChildren();
  const mode = $("#color-by").value;
  if (mode === "tag" && state.surface) {
    const names = state.surface.tag_names || {};
    const used = new Set(state.surface.tags);
    for (const tag of [...used].sort((a, b) => a - b)) {
      const sw = el("span", { class: "swatch" });
      sw.style.background = tagColor(tag);
      list.append(el("li", {}, sw, `${names[String(tag)] || `tag ${tag}`} (${tag})`));
    }
  } else {
    const ramp = el("span", { class: "ramp" });
    ramp.style.background = rampCss();
    const [lo, hi] = mode === "shape" ? ["0", "1 (equilateral)"] : ["0°", `${QUALITY_FULL_DEG}° and more`];
    const what = mode === "shape" ? "triangle shape" : "min. dihedral angle of the face's tet";
    list.append(el("li", {}, `${what}: ${lo}`, ramp, hi));
  }
}

function drawQuality() {
  if (state.report) drawHistogram($("#histogram"), state.report, { log: $("#hist-log").checked });
}

const FIGURES = [
  ["n_vertices", "Vertices"],
  ["n_tets", "Tetrahedra"],
  ["n_boundary_faces", "Boundary triangles"],
  ["dihedral_min_deg", "Min. dihedral angle (°)"],
  ["dihedral_max_deg", "Max. dihedral angle (°)"],
  ["dihedral_mean_deg", "Mean dihedral angle (°)"],
  ["n_tets_min_dihedral_below_10", "Tets with an angle below 10°"],
  ["n_tets_min_dihedral_below_15", "Tets with an angle below 15°"],
  ["radius_ratio_min", "Min. radius ratio"],
  ["radius_ratio_mean", "Mean radius ratio"],
  ["n_inverted_tets", "Inverted tets"],
  ["volume", "Volume"],
  ["boundary_closed", "Boundary closed"],
  ["boundary_manifold", "Boundary manifold"],
  ["n_sharp_edges", "Sharp edges"],
  ["proximity_max_h", "Max. distance to the surface (h)"],
  ["optimized", "Optimized"],
  ["time_total_s", "Meshing time (s)"],
  ["peak_rss_mb", "Peak memory (MB)"],
];

function reportTable(report) {
  const body = $("#report-table tbody");
  body.replaceChildren();
  for (const [key, label] of FIGURES) {
    if (!(key in report)) continue;
    body.append(el("tr", {}, el("th", { scope: "row", text: label }), el("td", { text: fmtNum(report[key], 4) })));
  }
}

function downloads(job) {
  const list = $("#download-list");
  list.replaceChildren();
  const add = (label, filename, fetcher) => {
    const b = el("button", { type: "button", text: label, "data-download": filename });
    b.addEventListener("click", () => saveAs(fetcher, filename));
    list.append(el("li", {}, b));
  };
  for (const fmt of FORMATS) {
    if (!job.outputs.includes(fmt)) continue;
    const name = fmt === "xdmf" ? `${job.id}.zip` : `${job.id}.${fmt}`;
    add(`Mesh (${fmt}${fmt === "xdmf" ? ", zip" : ""})`, name, () => api.mesh(job.id, fmt));
  }
  add("Quality report (JSON)", `${job.id}.report.json`, () => api.reportFile(job.id));
  add("Job description (JSON)", `${job.id}.job.json`, () => api.description(job.id));
  const missing = FORMATS.filter((f) => !job.outputs.includes(f));
  if (missing.length) {
    list.append(el("li", { class: "muted", text: `Not produced: ${missing.join(", ")} (tick them under Outputs and submit again).` }));
  }
}

async function saveAs(fetcher, filename) {
  try {
    const resp = await fetcher();
    const blob = await resp.blob();
    const url = URL.createObjectURL(blob);
    const a = el("a", { href: url, download: filename });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (err) {
    $("#d-error").textContent = `Download failed: ${err.message}`;
  }
}

// --- API key ---------------------------------------------------------------------------------

function keyNeeded(err) {
  const s = $("#key-status");
  s.textContent = apiKey() ? `The key was refused: ${err.message}` : "This server needs an API key.";
  s.className = "status bad";
  $("#api-key").focus();
}

function keyStatus() {
  const s = $("#key-status");
  if (apiKey()) {
    s.textContent = "Using the stored key.";
    s.className = "status ok";
  } else {
    s.textContent = config.keys_required ? "This server needs an API key." : "Local server: no key needed.";
    s.className = config.keys_required ? "status bad" : "status";
  }
}

// --- wiring ----------------------------------------------------------------------------------

function init() {
  document.body.classList.add("ready");
  const gallery = $("#gallery");
  for (const g of GALLERY) gallery.append(el("option", { value: g.id, text: g.title }));
  gallery.addEventListener("change", () => loadExample(gallery.value));

  const outputs = $("#f-outputs");
  for (const fmt of FORMATS) {
    const box = el("input", { type: "checkbox", value: fmt, id: `f-out-${fmt}` });
    box.addEventListener("change", editorFromFields);
    outputs.append(el("label", { for: `f-out-${fmt}` }, box, ` ${fmt}`));
  }
  for (const f of FIELDS) {
    $(`#${f.id}`).addEventListener(f.kind === "bool" ? "change" : "input", editorFromFields);
  }
  $("#editor").addEventListener("input", () => {
    fieldsFromEditor();
    scheduleValidate();
  });
  $("#submit-btn").addEventListener("click", submitJob);
  $("#cancel-btn").addEventListener("click", cancelJob);

  const drop = $("#drop");
  const file = $("#file");
  drop.addEventListener("dragover", (ev) => {
    ev.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (ev) => {
    ev.preventDefault();
    drop.classList.remove("over");
    if (ev.dataTransfer.files.length) uploadFile(ev.dataTransfer.files[0]);
  });
  drop.addEventListener("keydown", (ev) => {
    if (ev.key === "Enter" || ev.key === " ") {
      ev.preventDefault();
      file.click();
    }
  });
  file.addEventListener("change", () => {
    if (file.files.length) uploadFile(file.files[0]);
    file.value = "";
  });

  $("#color-by").addEventListener("change", () => {
    viewer?.setColorBy($("#color-by").value);
    legend();
  });
  $("#show-edges").addEventListener("change", () => viewer?.setEdges($("#show-edges").checked));
  for (const id of ["#clip-on", "#clip-axis", "#clip-pos"]) {
    $(id).addEventListener("input", () => viewer?.setClip(clipOptions()));
  }
  $("#reset-view").addEventListener("click", () => viewer?.resetView());
  $("#hist-log").addEventListener("change", drawQuality);
  window.addEventListener("resize", drawQuality);

  $("#key-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    setApiKey($("#api-key").value.trim());
    $("#api-key").value = "";
    keyStatus();
    refreshList();
    scheduleValidate(0);
  });
  $("#key-forget").addEventListener("click", () => {
    setApiKey("");
    keyStatus();
    refreshList();
  });
  keyStatus();

  loadExample(GALLERY[0].id);
  refreshList();
  setInterval(() => {
    if (!document.hidden) refreshList();
  }, LIST_MS);
}

init();
