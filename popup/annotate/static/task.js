// Popup worker task: crop the vehicle (step 1), draw length, width and height lines (step 2), submit.
// All coordinates kept and sent are source-image pixels; canvases only scale for display.
"use strict";
(function () {
  const ENTRIES = ["length", "width", "height"];
  const COLORS = { length: "#ff3b30", width: "#34c759", height: "#0a84ff" };
  const NAMES = { length: "Length", width: "Width", height: "Height" };
  const HINTS = {
    length: "Draw along the side of the vehicle, front to back, on an edge of its box.",
    width: "Draw across the front or the back of the vehicle, left to right, on an edge of its box.",
    height: "Draw straight up from the ground to the roof line, on a corner of the vehicle.",
  };
  const token = decodeURIComponent(location.pathname.split("/")[2] || "");
  const api = (p) => `/task/${encodeURIComponent(token)}/api/${p}`;
  const $ = (id) => document.getElementById(id);
  const HANDLE = 9; // screen px to grab a corner or an endpoint

  let task = null;      // {worker, image_size, assignments}
  let current = -1;     // index into task.assignments
  let img = null;       // HTMLImageElement of the current frame
  let st = null;        // state of the current assignment (persisted in localStorage)
  let cropView = null;  // {s} source->canvas scale of the step-1 canvas
  let drawView = null;  // {x0, y0, s} of the modal canvas
  let previewView = null;
  let modalEntry = null, modalStart = 0, modalLines = null;
  let drag = null;

  const key = (a) => `popup:${token}:${a.frame}:${a.target}`;
  const save = () => { if (st && current >= 0) localStorage.setItem(key(task.assignments[current]), JSON.stringify(st)); };
  const newId = () => {
    const b = new Uint8Array(16); crypto.getRandomValues(b);
    return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
  };
  const W = () => task.image_size[0], H = () => task.image_size[1];
  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));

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
  async function load() {
    let r;
    try { r = await fetch(api("assignments")); } catch (e) { showMessage("Cannot reach the server. Reload the page to try again.", true); return; }
    if (!r.ok) { showMessage((await r.json().catch(() => ({}))).error || `Error ${r.status}`, true); return; }
    task = await r.json();
    if (localStorage.getItem(`popup:${token}:instructions`) === "read") nextAssignment();
    else show("instructions");
  }

  function nextAssignment() {
    const i = task.assignments.findIndex((a) => !a.done);
    if (i < 0) {
      show("finish");
      $("progress").textContent = `${task.assignments.length} of ${task.assignments.length} done`;
      $("finish-text").textContent = `You annotated all ${task.assignments.length} frames of this task. You can close this page.`;
      return;
    }
    openAssignment(i);
  }

  function openAssignment(i) {
    current = i;
    const a = task.assignments[i];
    const done = task.assignments.filter((x) => x.done).length;
    $("progress").textContent = `Frame ${done + 1} of ${task.assignments.length}`;
    $("task-title").textContent = `Frame ${done + 1} of ${task.assignments.length}: ${a.target} (${a.target_label})`;
    $("target-name-1").textContent = `${a.target} (${a.target_label})`;
    $("target-name-2").textContent = `${a.target} (${a.target_label})`;
    const stored = localStorage.getItem(key(a));
    st = stored ? JSON.parse(stored) : null;
    if (!st || !st.entries) {
      st = { id: newId(), crop: null, step: 1, entries: {} };
      for (const e of ENTRIES) st.entries[e] = { lines: [], skipped: false, reason: null, text: "", seconds: 0 };
      save();
    }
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

  // --- step 1: the crop box -----------------------------------------------------------------
  function setupCropCanvas() {
    const c = $("crop-canvas");
    const maxW = Math.min(1200, document.querySelector("main").clientWidth - 10);
    const s = Math.min(maxW / W(), 640 / H());
    c.width = Math.round(W() * s); c.height = Math.round(H() * s);
    cropView = { s };
    drawCrop();
  }
  function drawCrop() {
    const c = $("crop-canvas"), ctx = c.getContext("2d"), s = cropView.s;
    ctx.drawImage(img, 0, 0, c.width, c.height);
    $("done-step1").disabled = !st.crop;
    if (!st.crop) return;
    const [x0, y0, x1, y1] = st.crop.map((v) => v * s);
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
  function cropDown(ev) {
    const c = $("crop-canvas"), [px, py] = canvasPoint(c, ev), s = cropView.s;
    const sx = clamp(px / s, 0, W()), sy = clamp(py / s, 0, H());
    if (st.crop) {
      const [x0, y0, x1, y1] = st.crop;
      const corners = [[0, 1], [2, 1], [0, 3], [2, 3]];
      for (const [ix, iy] of corners) {
        if (Math.abs(st.crop[ix] * s - px) <= HANDLE && Math.abs(st.crop[iy] * s - py) <= HANDLE) {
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
    const c = $("crop-canvas"), [px, py] = canvasPoint(c, ev), s = cropView.s;
    const sx = clamp(px / s, 0, W()), sy = clamp(py / s, 0, H());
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
    if (st.crop[2] - st.crop[0] < 4 || st.crop[3] - st.crop[1] < 4) st.crop = null;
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
    previewView = fitView(c, Math.min(900, document.querySelector("main").clientWidth - 10), 460);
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

  function openModal(entry) {
    modalEntry = entry; modalStart = performance.now();
    const en = st.entries[entry];
    modalLines = en.skipped ? [] : en.lines.map((l) => ({ p: l.p.map((q) => q.slice()), closer: l.closer, answered: l.answered }));
    $("modal-title").textContent = `${NAMES[entry]} of ${task.assignments[current].target}`;
    $("modal-hint").textContent = HINTS[entry] + " Press and drag to draw; drag an end dot to adjust.";
    $("skip-panel").classList.add("hidden");
    $("modal-buttons").classList.remove("hidden");
    $("modal").classList.remove("hidden");
    drawView = fitView($("draw-canvas"), Math.min(920, window.innerWidth - 80), Math.min(520, window.innerHeight - 320));
    renderModal();
  }
  function renderModal() {
    const others = ENTRIES.filter((e) => e !== modalEntry && !st.entries[e].skipped).map((e) => [e, st.entries[e].lines]);
    paintRegion($("draw-canvas"), drawView, [...others, [modalEntry, modalLines]], modalEntry);
    const list = $("line-list");
    list.replaceChildren();
    modalLines.forEach((ln, k) => {
      const li = document.createElement("li");
      const q = document.createElement("span");
      q.textContent = `Line ${k + 1}: is end ${k + 1}B closer to the camera than end ${k + 1}A? `;
      li.append(q);
      for (const [label, value] of [["Yes", 1], ["No", 0], ["Not sure", null]]) {
        const l = document.createElement("label"), r = document.createElement("input");
        r.type = "radio"; r.name = `closer-${k}`; r.value = String(value);
        r.checked = ln.answered && ln.closer === value;
        r.addEventListener("change", () => { ln.closer = value; ln.answered = true; renderModal(); });
        l.append(r, " " + label); li.append(l);
      }
      const er = document.createElement("button");
      er.type = "button"; er.textContent = "Erase"; er.className = "erase";
      er.addEventListener("click", () => { modalLines.splice(k, 1); renderModal(); });
      li.append(er);
      list.append(li);
    });
    $("modal-save").disabled = modalLines.length === 0 || modalLines.some((l) => !l.answered);
    $("modal-save").title = modalLines.length === 0 ? "Draw at least one line, or press I cannot draw" : modalLines.some((l) => !l.answered) ? "Answer the question for each line" : "";
  }
  function closeModal(commit) {
    const en = st.entries[modalEntry];
    en.seconds += (performance.now() - modalStart) / 1000;
    if (commit) { en.lines = modalLines; en.skipped = false; en.reason = null; en.text = ""; }
    save();
    $("modal").classList.add("hidden");
    modalEntry = null; drag = null;
    setupPreview();
  }
  const toSource = (c, view, ev) => {
    const [px, py] = canvasPoint(c, ev);
    return [clamp(view.x0 + px / view.s, 0, W()), clamp(view.y0 + py / view.s, 0, H())];
  };
  function drawDown(ev) {
    const c = $("draw-canvas"), [px, py] = canvasPoint(c, ev);
    for (let k = modalLines.length - 1; k >= 0; k--) {
      for (let j = 0; j < 2; j++) {
        const [x, y] = modalLines[k].p[j];
        if (Math.hypot((x - drawView.x0) * drawView.s - px, (y - drawView.y0) * drawView.s - py) <= HANDLE) {
          drag = { line: modalLines[k], end: j }; c.setPointerCapture(ev.pointerId); return;
        }
      }
    }
    const p = toSource(c, drawView, ev);
    const ln = { p: [p, p.slice()], closer: null, answered: false, fresh: true };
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
    delete ln.fresh;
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
        for (const ln of en.lines) lines.push({ entry: e, points: ln.p, closer_end: ln.closer, seconds });
      }
    }
    return { id: st.id, frame: a.frame, target: a.target, crop: st.crop, lines };
  }
  async function submit() {
    $("submit").disabled = true;
    showMessage("Saving…", false);
    let r;
    try {
      r = await fetch(api("submissions"), { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body()) });
    } catch (e) {
      showMessage("Could not reach the server. Your work is kept in this browser; press Submit again to retry.", true);
      $("submit").disabled = false; return;
    }
    if (r.ok || r.status === 409) {
      localStorage.removeItem(key(task.assignments[current]));
      task.assignments[current].done = true;
      showMessage(r.status === 409 ? "This frame had already been submitted." : "", false);
      nextAssignment();
      return;
    }
    const err = await r.json().catch(() => ({}));
    showMessage(`The server did not accept this frame: ${err.error || r.status}`, true);
    $("submit").disabled = false;
  }

  // --- wiring -----------------------------------------------------------------------------------
  function wire() {
    $("start").addEventListener("click", () => { localStorage.setItem(`popup:${token}:instructions`, "read"); nextAssignment(); });
    $("show-instructions").addEventListener("click", () => show("instructions"));
    const cc = $("crop-canvas");
    cc.addEventListener("pointerdown", cropDown); cc.addEventListener("pointermove", cropMove);
    cc.addEventListener("pointerup", cropUp); cc.addEventListener("pointercancel", cropUp);
    $("done-step1").addEventListener("click", () => { if (st.crop) showStep(2); });
    $("back-step1").addEventListener("click", () => showStep(1));
    for (const e of ENTRIES) $(`open-${e}`).addEventListener("click", () => openModal(e));
    const dc = $("draw-canvas");
    dc.addEventListener("pointerdown", drawDown); dc.addEventListener("pointermove", drawMove);
    dc.addEventListener("pointerup", drawUp); dc.addEventListener("pointercancel", drawUp);
    $("erase-all").addEventListener("click", () => { modalLines = []; renderModal(); });
    $("modal-cancel").addEventListener("click", () => closeModal(false));
    $("modal-save").addEventListener("click", () => closeModal(true));
    $("cannot-draw").addEventListener("click", () => {
      $("skip-panel").classList.remove("hidden"); $("modal-buttons").classList.add("hidden");
      const en = st.entries[modalEntry];
      for (const r of document.querySelectorAll("input[name=reason]")) r.checked = r.value === en.reason;
      $("reason-text").value = en.text || "";
    });
    $("cancel-skip").addEventListener("click", () => { $("skip-panel").classList.add("hidden"); $("modal-buttons").classList.remove("hidden"); });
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
    $("submit").addEventListener("click", submit);
    window.addEventListener("resize", () => { if (current >= 0 && st && !$("task").classList.contains("hidden")) showStep(st.step); });
  }

  // For scripted use (tests, accessibility tools): where a source-image pixel is on the page.
  window.popupTask = {
    toClient(kind, x, y) {
      const c = $(kind === "crop" ? "crop-canvas" : kind === "preview" ? "preview-canvas" : "draw-canvas");
      const r = c.getBoundingClientRect();
      const v = kind === "crop" ? { x0: 0, y0: 0, s: cropView.s } : kind === "preview" ? previewView : drawView;
      return [r.left + (x - v.x0) * v.s * (r.width / c.width), r.top + (y - v.y0) * v.s * (r.height / c.height)];
    },
    state: () => JSON.parse(JSON.stringify(st)),
    current: () => (current >= 0 ? task.assignments[current] : null),
    body: () => body(),
  };

  wire();
  load();
})();
