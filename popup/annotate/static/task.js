// Popup worker task: find the outlined vehicle and box it (step 1), draw length, width and height lines (step 2),
// submit. All coordinates kept and sent are source-image pixels; canvases only scale for display.
"use strict";
(function () {
  const ENTRIES = ["length", "width", "height"];
  const COLORS = { length: "#ff3b30", width: "#34c759", height: "#0a84ff" };
  const HINT_COLOR = "#ff2dd1";
  const NAMES = { length: "Length", width: "Width", height: "Height" };
  const HINTS = {
    length: "Draw along the side of the vehicle, front to back, on an edge of its box.",
    width: "Draw across the front or the back of the vehicle, left to right, on an edge of its box.",
    height: "Draw straight up from the ground to the roof line, on a corner of the vehicle.",
  };
  const ZOOMS = [1, 1.5, 2, 3, 4, 6, 8];
  const token = decodeURIComponent(location.pathname.split("/")[2] || "");
  const params = new URLSearchParams(location.search);
  const PLATFORM_KEYS = ["assignmentId", "hitId", "workerId", "turkSubmitTo", "PROLIFIC_PID", "STUDY_ID", "SESSION_ID"];
  const platformQuery = () => {
    const q = new URLSearchParams();
    for (const k of PLATFORM_KEYS) if (params.get(k)) q.set(k, params.get(k));
    const s = q.toString();
    return s ? `?${s}` : "";
  };
  const api = (p) => `/task/${encodeURIComponent(token)}/api/${p}`;
  const $ = (id) => document.getElementById(id);
  const coarse = window.matchMedia && window.matchMedia("(pointer: coarse)").matches;
  const HANDLE = coarse ? 16 : 10; // screen px to grab a corner or an endpoint

  let task = null;      // {worker, image_size, assignments, preview, closed, external_submit, completion_code}
  let current = -1;     // index into task.assignments
  let img = null;       // HTMLImageElement of the current frame
  let st = null;        // state of the current assignment (persisted in localStorage)
  let cropView = null;  // {x0, y0, s} of the step-1 canvas
  let zoom = 0;         // index into ZOOMS
  let drawView = null;  // {x0, y0, s} of the modal canvas
  let previewView = null;
  let modalEntry = null, modalStart = 0, modalLines = null, modalOpener = null;
  let drag = null;
  let stepStart = 0;

  const key = (a) => `popup:${token}:${a.frame}:${a.target}`;
  const save = () => { if (st && current >= 0) localStorage.setItem(key(task.assignments[current]), JSON.stringify(st)); };
  const newId = () => {
    const b = new Uint8Array(16); crypto.getRandomValues(b);
    return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
  };
  const W = () => task.image_size[0], H = () => task.image_size[1];
  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));
  const mainWidth = () => document.querySelector("main").clientWidth - 2;
  const label = (a) => `${a.target} (${a.target_label})`;

  function showMessage(text, isError) {
    const m = $("message");
    m.textContent = text;
    m.classList.toggle("error", !!isError);
    m.classList.toggle("hidden", !text);
  }
  function show(section) {
    for (const id of ["instructions", "task", "finish"]) $(id).classList.toggle("hidden", id !== section);
  }

  // --- loading ----------------------------------------------------------------------
  async function fetchTask() {
    const r = await fetch(api("assignments") + platformQuery());
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.error || `Error ${r.status}`);
    return data;
  }
  async function load() {
    try { task = await fetchTask(); } catch (e) {
      showMessage(e instanceof TypeError ? "Cannot reach the server. Reload the page to try again." : e.message, true);
      return;
    }
    $("preview-banner").classList.toggle("hidden", !task.preview);
    $("start").disabled = task.preview;
    if (task.preview) { $("start").textContent = "Accept the task on the platform to start"; show("instructions"); return; }
    if (task.closed) { finish("This job is closed", "The requester accepts no more work on this job. Thank you."); return; }
    if (localStorage.getItem(`popup:${token}:instructions`) === "read") nextAssignment();
    else show("instructions");
  }

  function frameOrder() {
    const frames = [];
    for (const a of task.assignments) if (!frames.includes(a.frame)) frames.push(a.frame);
    return frames;
  }
  function progressText(i) {
    const a = task.assignments[i], frames = frameOrder();
    const here = task.assignments.filter((x) => x.frame === a.frame);
    const done = task.assignments.filter((x) => x.done).length;
    return `Frame ${frames.indexOf(a.frame) + 1} of ${frames.length}, vehicle ${here.indexOf(a) + 1} of ${here.length}` +
      ` (${done} of ${task.assignments.length} done)`;
  }

  function nextAssignment() {
    const i = task.assignments.findIndex((a) => !a.done);
    if (i < 0) { finishAll(); return; }
    openAssignment(i);
  }
  async function finishAll() {
    try { task = await fetchTask(); } catch (e) { /* keep what we have */ }
    const n = task.assignments.length, frames = frameOrder().length;
    $("progress").textContent = `${frames} of ${frames} frames done`;
    finish("All done, thank you!", `You annotated all ${n} vehicle${n === 1 ? "" : "s"} in ${frames} frame${frames === 1 ? "" : "s"} of this task.`);
  }
  function finish(title, text) {
    show("finish");
    $("finish-title").textContent = title;
    $("finish-text").textContent = text;
    const code = task && task.completion_code;
    $("code-box").classList.toggle("hidden", !code);
    $("completion-code").textContent = code || "";
    const canPost = code && task.external_submit && params.get("assignmentId") && !task.preview;
    $("external-form").classList.toggle("hidden", !canPost);
    if (canPost) {
      $("external-form").action = task.external_submit;
      $("external-assignment").value = params.get("assignmentId");
      $("external-code").value = code;
    }
    if (code && params.get("PROLIFIC_PID")) $("finish-text").textContent += " Paste the completion code into Prolific.";
  }

  function openAssignment(i) {
    current = i;
    $("not-visible").disabled = false;
    const a = task.assignments[i];
    $("progress").textContent = progressText(i);
    $("task-title").textContent = `${progressText(i).split(" (")[0]}: ${label(a)}`;
    $("target-name-2").textContent = label(a);
    $("step1-text").replaceChildren();
    if (a.hint) {
      const b = document.createElement("b"); b.className = "hint-key"; b.textContent = "dashed pink box";
      $("step1-text").append(`The vehicle to measure, ${label(a)}, is outlined with a `, b,
        ". Drag a tight box around it (drag a corner to resize, inside to move).");
    } else {
      $("step1-text").append(`Drag a box around ${label(a)}. Drag a corner to resize, inside to move.`);
    }
    const stored = localStorage.getItem(key(a));
    st = stored ? JSON.parse(stored) : null;
    if (!st || !st.entries) {
      st = { id: newId(), crop: null, step: 1, entries: {} };
      for (const e of ENTRIES) st.entries[e] = { lines: [], skipped: false, reason: null, text: "", seconds: 0 };
      save();
    }
    zoom = defaultZoom(a);
    stepStart = performance.now();
    img = new Image();
    img.onload = () => { show("task"); showStep(st.step); };
    img.onerror = () => showMessage("The picture could not be loaded. Reload the page to try again.", true);
    img.src = api(`frames/${a.frame}`);
  }

  function showStep(step) {
    st.step = step; save();
    $("step1").classList.toggle("hidden", step !== 1);
    $("step2").classList.toggle("hidden", step !== 2);
    if (step === 1) setupCropCanvas(); else setupPreview();
  }

  // --- step 1: the crop box, zoomed on the hint ------------------------------------------------
  function defaultZoom(a) {
    if (!a.hint) return 0;
    const w = a.hint[2] - a.hint[0];
    const fitS = Math.min(mainWidth() / W(), 640 / H());
    // zoom until the vehicle is about a quarter of the view's width (at most 6x: the street stays in view)
    for (let k = ZOOMS.length - 1; k >= 0; k--) if (ZOOMS[k] <= 6 && w * fitS * ZOOMS[k] <= mainWidth() / 4) return k;
    return 0;
  }
  function focusPoint() {
    const a = task.assignments[current];
    const b = st.crop || a.hint;
    return b ? [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2] : [W() / 2, H() / 2];
  }
  function setupCropCanvas() {
    const c = $("crop-canvas");
    const maxW = Math.min(1200, mainWidth());
    const fit = Math.min(maxW / W(), 640 / H());
    const s = fit * ZOOMS[zoom];
    // zoomed in, a wide picture on a narrow screen gets a taller window (at least 0.6 of its width)
    const ch = Math.min(Math.max(H() * fit, zoom ? Math.min(0.6 * maxW, 0.5 * window.innerHeight, 640) : 0), H() * s);
    const vw = W() / ZOOMS[zoom], vh = ch / s;
    const [fx, fy] = focusPoint();
    const x0 = clamp(fx - vw / 2, 0, W() - vw), y0 = clamp(fy - vh / 2, 0, H() - vh);
    c.width = Math.round(W() * fit); c.height = Math.round(ch);
    cropView = { x0, y0, s };
    $("zoom-in").disabled = zoom >= ZOOMS.length - 1;
    $("zoom-out").disabled = zoom <= 0;
    $("zoom-all").disabled = zoom === 0;
    drawCrop();
  }
  function strokeHint(ctx, view, a, width) {
    if (!a.hint) return;
    const [x0, y0, x1, y1] = a.hint.map((v, i) => (v - (i % 2 ? view.y0 : view.x0)) * view.s);
    ctx.save();
    ctx.strokeStyle = HINT_COLOR; ctx.lineWidth = width; ctx.setLineDash([7, 5]);
    ctx.strokeRect(x0 - 3, y0 - 3, x1 - x0 + 6, y1 - y0 + 6);
    ctx.setLineDash([]);
    ctx.font = "bold 14px system-ui"; ctx.fillStyle = HINT_COLOR; ctx.strokeStyle = "#000"; ctx.lineWidth = 3;
    const tx = clamp(x0 - 3, 2, ctx.canvas.width - 80), ty = y0 - 8 > 14 ? y0 - 8 : y1 + 20;
    ctx.strokeText(a.target, tx, ty); ctx.fillText(a.target, tx, ty);
    ctx.restore();
  }
  function drawCrop() {
    const c = $("crop-canvas"), ctx = c.getContext("2d"), v = cropView;
    ctx.imageSmoothingEnabled = true; ctx.imageSmoothingQuality = "high";
    ctx.drawImage(img, v.x0, v.y0, c.width / v.s, c.height / v.s, 0, 0, c.width, c.height);
    $("done-step1").disabled = !st.crop;
    strokeHint(ctx, v, task.assignments[current], 2);
    if (!st.crop) return;
    const [x0, y0, x1, y1] = [(st.crop[0] - v.x0) * v.s, (st.crop[1] - v.y0) * v.s, (st.crop[2] - v.x0) * v.s, (st.crop[3] - v.y0) * v.s];
    ctx.fillStyle = "rgba(0,0,0,0.35)";
    ctx.fillRect(0, 0, c.width, y0); ctx.fillRect(0, y1, c.width, c.height - y1);
    ctx.fillRect(0, y0, x0, y1 - y0); ctx.fillRect(x1, y0, c.width - x1, y1 - y0);
    ctx.strokeStyle = "#ffd60a"; ctx.lineWidth = 2; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    ctx.fillStyle = "#ffd60a";
    for (const [x, y] of [[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) ctx.fillRect(x - 5, y - 5, 10, 10);
  }
  function canvasPoint(c, ev) {
    const r = c.getBoundingClientRect();
    return [(ev.clientX - r.left) * (c.width / r.width), (ev.clientY - r.top) * (c.height / r.height)];
  }
  const toSource = (c, view, ev) => {
    const [px, py] = canvasPoint(c, ev);
    return [clamp(view.x0 + px / view.s, 0, W()), clamp(view.y0 + py / view.s, 0, H())];
  };
  function cropDown(ev) {
    const c = $("crop-canvas"), [px, py] = canvasPoint(c, ev), v = cropView;
    const [sx, sy] = toSource(c, v, ev);
    const scr = (r) => (c.width / c.getBoundingClientRect().width) * r; // handle size in canvas px
    if (st.crop) {
      const [x0, y0, x1, y1] = st.crop;
      for (const [ix, iy] of [[0, 1], [2, 1], [0, 3], [2, 3]]) {
        if (Math.abs((st.crop[ix] - v.x0) * v.s - px) <= scr(HANDLE) && Math.abs((st.crop[iy] - v.y0) * v.s - py) <= scr(HANDLE)) {
          drag = { kind: "corner", ix, iy }; c.setPointerCapture(ev.pointerId); return;
        }
      }
      if (sx > x0 && sx < x1 && sy > y0 && sy < y1) {
        drag = { kind: "move", start: [sx, sy], box: st.crop.slice() }; c.setPointerCapture(ev.pointerId); return;
      }
    }
    st.crop = [sx, sy, sx, sy];
    drag = { kind: "corner", ix: 2, iy: 3 };
    c.setPointerCapture(ev.pointerId);
  }
  function cropMove(ev) {
    if (!drag) return;
    const [sx, sy] = toSource($("crop-canvas"), cropView, ev);
    if (drag.kind === "corner") { st.crop[drag.ix] = sx; st.crop[drag.iy] = sy; }
    else {
      const [bx0, by0, bx1, by1] = drag.box;
      const dx = clamp(sx - drag.start[0], -bx0, W() - bx1), dy = clamp(sy - drag.start[1], -by0, H() - by1);
      st.crop = [bx0 + dx, by0 + dy, bx1 + dx, by1 + dy];
    }
    drawCrop();
  }
  function cropUp() {
    if (!drag) return;
    drag = null;
    const [a, b, c, d] = st.crop;
    st.crop = [Math.min(a, c), Math.min(b, d), Math.max(a, c), Math.max(b, d)];
    if ((st.crop[2] - st.crop[0]) * cropView.s < 4 || (st.crop[3] - st.crop[1]) * cropView.s < 4) st.crop = null;
    save(); drawCrop();
  }

  // --- step 2: entries and the drawing window ------------------------------------------------
  function cropRegion() {
    const [x0, y0, x1, y1] = st.crop, m = 0.12 * Math.max(x1 - x0, y1 - y0);
    return [clamp(x0 - m, 0, W()), clamp(y0 - m, 0, H()), clamp(x1 + m, 0, W()), clamp(y1 + m, 0, H())];
  }
  function fitView(c, maxW, maxH) {
    const [rx0, ry0, rx1, ry1] = cropRegion();
    const s = Math.min(maxW / (rx1 - rx0), maxH / (ry1 - ry0), 8);
    c.width = Math.round((rx1 - rx0) * s); c.height = Math.round((ry1 - ry0) * s);
    return { x0: rx0, y0: ry0, s };
  }
  function paintRegion(c, view, linesByEntry, active) {
    const ctx = c.getContext("2d");
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(img, view.x0, view.y0, c.width / view.s, c.height / view.s, 0, 0, c.width, c.height);
    const [x0, y0, x1, y1] = st.crop;
    ctx.strokeStyle = "rgba(255,214,10,0.6)"; ctx.setLineDash([6, 4]); ctx.lineWidth = 1;
    ctx.strokeRect((x0 - view.x0) * view.s, (y0 - view.y0) * view.s, (x1 - x0) * view.s, (y1 - y0) * view.s);
    ctx.setLineDash([]);
    for (const [entry, lines] of linesByEntry) {
      lines.forEach((ln, k) => {
        const [[ax, ay], [bx, by]] = ln.p.map(([x, y]) => [(x - view.x0) * view.s, (y - view.y0) * view.s]);
        ctx.strokeStyle = COLORS[entry]; ctx.lineWidth = entry === active ? 3 : 2;
        ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
        if (entry === active) {
          ctx.fillStyle = "#fff"; ctx.strokeStyle = COLORS[entry]; ctx.lineWidth = 2;
          for (const [x, y] of [[ax, ay], [bx, by]]) { ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.fill(); ctx.stroke(); }
          ctx.font = "bold 13px system-ui"; ctx.fillStyle = "#fff"; ctx.strokeStyle = "#000"; ctx.lineWidth = 3;
          for (const [lab, x, y] of [[`${k + 1}A`, ax, ay], [`${k + 1}B`, bx, by]]) { ctx.strokeText(lab, x + 7, y - 7); ctx.fillText(lab, x + 7, y - 7); }
        }
      });
    }
  }
  function setupPreview() {
    const c = $("preview-canvas");
    previewView = fitView(c, Math.min(900, mainWidth()), 460);
    paintRegion(c, previewView, ENTRIES.filter((e) => !st.entries[e].skipped).map((e) => [e, st.entries[e].lines]), null);
    let all = true;
    for (const e of ENTRIES) {
      const en = st.entries[e], b = $(`open-${e}`);
      const done = en.skipped || en.lines.length > 0;
      all = all && done;
      b.classList.toggle("done", !en.skipped && en.lines.length > 0);
      b.classList.toggle("skipped", en.skipped);
      b.textContent = en.skipped ? `${NAMES[e]}: cannot draw` : en.lines.length ? `${NAMES[e]}: ${en.lines.length} line${en.lines.length > 1 ? "s" : ""}` : `${NAMES[e]}`;
    }
    $("submit").disabled = !all;
  }

  function modalFocusables() {
    return Array.from($("modal").querySelectorAll("button, input, [tabindex='0']"))
      .filter((el) => !el.disabled && el.offsetParent !== null);
  }
  function openModal(entry) {
    modalEntry = entry; modalStart = performance.now(); modalOpener = document.activeElement;
    const en = st.entries[entry];
    modalLines = en.skipped ? [] : en.lines.map((l) => ({ p: l.p.map((q) => q.slice()), closer: l.closer, answered: l.answered, front: l.front, frontAnswered: l.frontAnswered }));
    $("modal-title").textContent = `${NAMES[entry]} of ${task.assignments[current].target}`;
    $("modal-hint").textContent = HINTS[entry] + " Press and drag to draw; drag an end dot to adjust.";
    $("skip-panel").classList.add("hidden");
    $("modal-buttons").classList.remove("hidden");
    $("modal").classList.remove("hidden");
    const box = $("modal").querySelector(".modal-box");
    const padX = box.offsetWidth - box.clientWidth + 2 * parseFloat(getComputedStyle(box).paddingLeft || "0");
    drawView = fitView($("draw-canvas"), Math.min(920, window.innerWidth - 24 - padX), Math.max(160, Math.min(520, window.innerHeight - 420)));
    renderModal();
    $("modal-title").focus();
  }
  function radioGroup(li, name, question, options, current_, answered, onPick) {
    const q = document.createElement("span"); q.className = "question"; q.textContent = question; li.append(q);
    const g = document.createElement("span"); g.className = "choices";
    for (const [text, value] of options) {
      const l = document.createElement("label"), r = document.createElement("input");
      r.type = "radio"; r.name = name; r.value = String(value);
      r.checked = answered && current_ === value;
      r.addEventListener("change", () => onPick(value));
      l.append(r, " " + text); g.append(l);
    }
    li.append(g);
  }
  function renderModal() {
    const others = ENTRIES.filter((e) => e !== modalEntry && !st.entries[e].skipped).map((e) => [e, st.entries[e].lines]);
    paintRegion($("draw-canvas"), drawView, [...others, [modalEntry, modalLines]], modalEntry);
    const list = $("line-list");
    const focused = document.activeElement && document.activeElement.name;
    list.replaceChildren();
    modalLines.forEach((ln, k) => {
      const li = document.createElement("li");
      radioGroup(li, `closer-${k}`, `Line ${k + 1}: is end ${k + 1}B closer to the camera than end ${k + 1}A?`,
        [["Yes", 1], ["No", 0], ["Not sure", null]], ln.closer, ln.answered,
        (v) => { ln.closer = v; ln.answered = true; renderModal(); });
      if (modalEntry === "length") {
        radioGroup(li, `front-${k}`, `Which end of line ${k + 1} is the front of the vehicle?`,
          [[`${k + 1}A`, 0], [`${k + 1}B`, 1], ["Not sure", null]], ln.front, ln.frontAnswered,
          (v) => { ln.front = v; ln.frontAnswered = true; renderModal(); });
      }
      const er = document.createElement("button");
      er.type = "button"; er.textContent = "Erase"; er.className = "erase";
      er.addEventListener("click", () => { modalLines.splice(k, 1); renderModal(); });
      li.prepend(er); // floats at the top right of its own line's questions
      list.append(li);
    });
    if (focused) { const el = list.querySelector(`input[name='${focused}']:checked`); if (el) el.focus(); }
    const unanswered = modalLines.some((l) => !l.answered || (modalEntry === "length" && !l.frontAnswered));
    $("modal-save").disabled = modalLines.length === 0 || unanswered;
    $("modal-save").title = modalLines.length === 0 ? "Draw at least one line, or press I cannot draw" : unanswered ? "Answer the questions for each line" : "";
  }
  function closeModal(commit) {
    const en = st.entries[modalEntry];
    en.seconds += (performance.now() - modalStart) / 1000;
    if (commit) { en.lines = modalLines; en.skipped = false; en.reason = null; en.text = ""; }
    save();
    $("modal").classList.add("hidden");
    modalEntry = null; drag = null;
    setupPreview();
    if (modalOpener && modalOpener.focus) modalOpener.focus();
  }
  function modalKeys(ev) {
    if (modalEntry === null) return;
    if (ev.key === "Escape") {
      ev.preventDefault();
      if (!$("skip-panel").classList.contains("hidden")) { $("cancel-skip").click(); return; }
      closeModal(false); return;
    }
    if (ev.key !== "Tab") return;
    const f = modalFocusables();
    if (!f.length) return;
    const i = f.indexOf(document.activeElement);
    if (ev.shiftKey && (i <= 0)) { ev.preventDefault(); f[f.length - 1].focus(); }
    else if (!ev.shiftKey && (i === f.length - 1 || i < 0)) { ev.preventDefault(); f[0].focus(); }
  }
  function drawDown(ev) {
    const c = $("draw-canvas"), [px, py] = canvasPoint(c, ev);
    const h = (c.width / c.getBoundingClientRect().width) * HANDLE;
    for (let k = modalLines.length - 1; k >= 0; k--) {
      for (let j = 0; j < 2; j++) {
        const [x, y] = modalLines[k].p[j];
        if (Math.hypot((x - drawView.x0) * drawView.s - px, (y - drawView.y0) * drawView.s - py) <= h) {
          drag = { line: modalLines[k], end: j }; c.setPointerCapture(ev.pointerId); return;
        }
      }
    }
    const p = toSource(c, drawView, ev);
    const ln = { p: [p, p.slice()], closer: null, answered: false, front: null, frontAnswered: false };
    modalLines.push(ln);
    drag = { line: ln, end: 1 };
    c.setPointerCapture(ev.pointerId);
  }
  function drawMove(ev) {
    if (!drag) return;
    drag.line.p[drag.end] = toSource($("draw-canvas"), drawView, ev);
    renderModal();
  }
  function drawUp() {
    if (!drag) return;
    const ln = drag.line; drag = null;
    const [[ax, ay], [bx, by]] = ln.p;
    if (Math.hypot(bx - ax, by - ay) * drawView.s < 4) modalLines.splice(modalLines.indexOf(ln), 1);
    renderModal();
  }

  // --- submitting ---------------------------------------------------------------------------
  function body() {
    const a = task.assignments[current], lines = [];
    for (const e of ENTRIES) {
      const en = st.entries[e], seconds = Math.round(en.seconds * 1000) / 1000;
      if (en.skipped) {
        const item = { entry: e, skipped: true, reason: en.reason, seconds };
        if (en.reason === "other") item.text = en.text;
        lines.push(item);
      } else {
        for (const ln of en.lines) {
          const item = { entry: e, points: ln.p, closer_end: ln.closer, seconds };
          if (e === "length" && ln.front !== null && ln.front !== undefined) item.front_end = ln.front;
          lines.push(item);
        }
      }
    }
    return { id: st.id, frame: a.frame, target: a.target, crop: st.crop, lines };
  }
  function notVisibleBody() {
    const a = task.assignments[current];
    return { id: st.id, frame: a.frame, target: a.target, not_visible: true,
      seconds: Math.round(performance.now() - stepStart) / 1000 };
  }
  async function post(payload, button) {
    if (task.preview) { showMessage("This is a preview: accept the task on the platform to submit work.", true); return; }
    button.disabled = true;
    showMessage("Saving…", false);
    let r;
    try {
      r = await fetch(api("submissions"), { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(payload) });
    } catch (e) {
      showMessage("Could not reach the server. Your work is kept in this browser; press the button again to retry.", true);
      button.disabled = false; return;
    }
    const data = await r.json().catch(() => ({}));
    if (r.ok) {
      localStorage.removeItem(key(task.assignments[current]));
      task.assignments[current].done = true;
      showMessage("", false);
      nextAssignment();
      return;
    }
    if (r.status === 409) {
      // Another tab or device got there first: say so, keep nothing silently, move on.
      localStorage.removeItem(key(task.assignments[current]));
      task.assignments[current].done = true;
      showMessage(`Not saved: ${data.error || "this frame was already submitted"}. Your lines in this tab were not stored.`, true);
      nextAssignment();
      return;
    }
    if (r.status === 410) {
      showMessage(data.error || "This job takes no more work.", true);
      finish("No more work here", data.error || "This job takes no more work. Thank you.");
      return;
    }
    showMessage(`The server did not accept this frame: ${data.error || r.status}`, true);
    button.disabled = false;
  }

  // --- wiring -----------------------------------------------------------------------------------
  function wire() {
    $("start").addEventListener("click", () => { localStorage.setItem(`popup:${token}:instructions`, "read"); nextAssignment(); });
    $("show-instructions").addEventListener("click", () => show("instructions"));
    const cc = $("crop-canvas");
    cc.addEventListener("pointerdown", cropDown); cc.addEventListener("pointermove", cropMove);
    cc.addEventListener("pointerup", cropUp); cc.addEventListener("pointercancel", cropUp);
    $("zoom-in").addEventListener("click", () => { zoom = Math.min(zoom + 1, ZOOMS.length - 1); setupCropCanvas(); });
    $("zoom-out").addEventListener("click", () => { zoom = Math.max(zoom - 1, 0); setupCropCanvas(); });
    $("zoom-all").addEventListener("click", () => { zoom = 0; setupCropCanvas(); });
    $("not-visible").addEventListener("click", () => post(notVisibleBody(), $("not-visible")));
    $("done-step1").addEventListener("click", () => { if (st.crop) showStep(2); });
    $("back-step1").addEventListener("click", () => showStep(1));
    for (const e of ENTRIES) $(`open-${e}`).addEventListener("click", () => openModal(e));
    const dc = $("draw-canvas");
    dc.addEventListener("pointerdown", drawDown); dc.addEventListener("pointermove", drawMove);
    dc.addEventListener("pointerup", drawUp); dc.addEventListener("pointercancel", drawUp);
    document.addEventListener("keydown", modalKeys);
    $("erase-all").addEventListener("click", () => { modalLines = []; renderModal(); });
    $("modal-cancel").addEventListener("click", () => closeModal(false));
    $("modal-save").addEventListener("click", () => closeModal(true));
    $("cannot-draw").addEventListener("click", () => {
      $("skip-panel").classList.remove("hidden"); $("modal-buttons").classList.add("hidden");
      const en = st.entries[modalEntry];
      for (const r of document.querySelectorAll("input[name=reason]")) r.checked = r.value === en.reason;
      $("reason-text").value = en.text || "";
      const first = document.querySelector("input[name=reason]"); if (first) first.focus();
    });
    $("cancel-skip").addEventListener("click", () => { $("skip-panel").classList.add("hidden"); $("modal-buttons").classList.remove("hidden"); $("cannot-draw").focus(); });
    $("confirm-skip").addEventListener("click", () => {
      const r = document.querySelector("input[name=reason]:checked");
      if (!r) { alert("Pick a reason."); return; }
      const text = $("reason-text").value.trim();
      if (r.value === "other" && !text) { alert("Tell us why in the text box."); return; }
      const en = st.entries[modalEntry];
      en.skipped = true; en.reason = r.value; en.text = r.value === "other" ? text : ""; en.lines = [];
      closeModal(false);
    });
    $("reason-text").addEventListener("focus", () => { document.querySelector("input[name=reason][value=other]").checked = true; });
    $("submit").addEventListener("click", () => post(body(), $("submit")));
    window.addEventListener("resize", () => { if (current >= 0 && st && !$("task").classList.contains("hidden")) showStep(st.step); });
  }

  // For scripted use (tests, accessibility tools): where a source-image pixel is on the page.
  window.popupTask = {
    toClient(kind, x, y) {
      const c = $(kind === "crop" ? "crop-canvas" : kind === "preview" ? "preview-canvas" : "draw-canvas");
      const r = c.getBoundingClientRect();
      const v = kind === "crop" ? cropView : kind === "preview" ? previewView : drawView;
      return [r.left + (x - v.x0) * v.s * (r.width / c.width), r.top + (y - v.y0) * v.s * (r.height / c.height)];
    },
    state: () => JSON.parse(JSON.stringify(st)),
    current: () => (current >= 0 ? task.assignments[current] : null),
    view: () => ({ ...cropView, zoom: ZOOMS[zoom] }),
    body: () => body(),
  };

  // Once a minute: tells the requester this worker is still at it, and tells the worker if the job was closed.
  setInterval(async () => {
    if (document.hidden || !task || task.preview || task.closed) return;
    try {
      const now = await fetchTask();
      if (now.closed) { task.closed = true; showMessage("The requester has closed this job: no more work can be submitted. Thank you.", true); }
    } catch (e) {
      if (!(e instanceof TypeError)) showMessage(e.message, true); // a withdrawn link says so; a network blip does not
    }
  }, 60000);

  wire();
  load();
})();
