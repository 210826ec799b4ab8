// Popup requester page: mark and correct targets (filmstrip of followed boxes), follow the work (submissions drawn
// on their frames, last activity per worker), reject work, revoke links, close a job, export.
// Everything from the server is inserted with textContent, never as HTML. The page refreshes itself.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const el = (tag, text, cls) => { const e = document.createElement(tag); if (text !== undefined) e.textContent = String(text); if (cls) e.className = cls; return e; };
  const COLORS = { length: "#ff3b30", width: "#34c759", height: "#0a84ff" };
  const HINT = "#ff2dd1", MARK = "#1f6feb";
  let token = "";
  let refreshS = 10;
  const images = new Map();   // frame id -> Promise<HTMLImageElement>
  const lastData = new Map(); // job id -> JSON of what the section shows
  const editors = new Map();  // job id -> {target, frame} of the open editor
  let busy = false;           // a drag or a request is in progress: do not rebuild

  function message(text, isError) {
    const m = $("message"); m.textContent = text; m.classList.toggle("error", !!isError); m.classList.toggle("hidden", !text);
  }
  async function call(method, path, body) {
    const init = { method, headers: { Authorization: `Bearer ${token}` } };
    if (body !== undefined) { init.headers["Content-Type"] = "application/json"; init.body = JSON.stringify(body); }
    const r = await fetch(path, init);
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    return data;
  }
  const get = (path) => call("GET", path);
  function frameImage(id) {
    if (!images.has(id)) {
      images.set(id, (async () => {
        const r = await fetch(`/api/frames/${encodeURIComponent(id)}`, { headers: { Authorization: `Bearer ${token}` } });
        if (!r.ok) throw new Error(`frame ${id}: HTTP ${r.status}`);
        const im = new Image(); im.src = URL.createObjectURL(await r.blob()); await im.decode(); return im;
      })());
    }
    return images.get(id);
  }
  function table(headers, rows) {
    const t = el("table"), head = el("tr");
    for (const h of headers) head.append(el("th", h));
    t.append(head);
    for (const row of rows) {
      const tr = el("tr");
      for (const v of row) { const td = el("td"); if (v instanceof Node) td.append(v); else td.textContent = String(v); tr.append(td); }
      t.append(tr);
    }
    return t;
  }
  const ago = (t) => {
    if (!t) return "never";
    const s = Math.max(0, Date.now() / 1000 - t);
    return s < 60 ? `${Math.round(s)} s ago` : s < 3600 ? `${Math.round(s / 60)} min ago` : s < 86400 ? `${Math.round(s / 3600)} h ago` : `${Math.round(s / 86400)} d ago`;
  };
  function button(text, cls, onClick) {
    const b = el("button", text, cls); b.type = "button";
    b.addEventListener("click", async () => {
      busy = true; b.disabled = true;
      try { await onClick(); } catch (e) { message(e.message, true); }
      finally { busy = false; b.disabled = false; }
    });
    return b;
  }

  // --- drawing helpers -------------------------------------------------------------------
  function drawBox(ctx, box, view, color, dashed, width) {
    if (!box) return;
    const [x0, y0, x1, y1] = [(box[0] - view.x0) * view.s, (box[1] - view.y0) * view.s, (box[2] - view.x0) * view.s, (box[3] - view.y0) * view.s];
    ctx.save(); ctx.strokeStyle = color; ctx.lineWidth = width || 2; if (dashed) ctx.setLineDash([6, 4]);
    ctx.strokeRect(x0, y0, x1 - x0, y1 - y0); ctx.restore();
  }
  async function paintFrame(canvas, frameId, view) {
    const im = await frameImage(frameId);
    const ctx = canvas.getContext("2d");
    ctx.drawImage(im, view.x0, view.y0, canvas.width / view.s, canvas.height / view.s, 0, 0, canvas.width, canvas.height);
    return ctx;
  }

  // --- targets: filmstrip and editor ------------------------------------------------------
  function targetSection(job, t, size) {
    const box = el("div", undefined, "target");
    box.dataset.target = t.id;
    const range = `${t.first_frame ?? "start"}..${t.last_frame ?? "end"}`;
    const marked = Object.keys(t.anchors).length;
    box.append(el("h4", `${t.id} (${t.label}): frames ${range}; ${marked ? `your box on ${marked} frame${marked > 1 ? "s" : ""}, followed to the others` : "no box yet: click a frame and draw a box around this vehicle"}`));
    const strip = el("div", undefined, "filmstrip");
    const thumbW = 168, thumbH = 112;
    let last = null; // absent frames show where the box was last seen
    for (const f of t.frames) {
      const fig = el("figure", undefined, `thumb st-${f.state}`);
      fig.dataset.frame = f.frame;
      if (["hidden", "out", "outside"].includes(f.state)) fig.classList.add("absent");
      const c = el("canvas"); c.width = thumbW; c.height = thumbH;
      fig.append(c, el("figcaption", `${f.frame}: ${f.state === "followed" ? "followed" : f.state === "marked" ? "your box" : f.state === "unknown" ? "no box" : f.state}`));
      const around = f.box || last;
      let view;
      if (around) { // zoomed on the box: about five box widths of street around it
        const w = Math.max(5 * (around[2] - around[0]), 3 * (around[3] - around[1]) * thumbW / thumbH, size[0] / 5);
        const sc = thumbW / Math.min(w, size[0]);
        const cx = (around[0] + around[2]) / 2, cy = (around[1] + around[3]) / 2;
        view = { x0: Math.min(Math.max(cx - thumbW / sc / 2, 0), size[0] - thumbW / sc), y0: Math.min(Math.max(cy - thumbH / sc / 2, 0), Math.max(size[1] - thumbH / sc, 0)), s: sc };
      } else { view = { x0: 0, y0: 0, s: thumbW / size[0] }; c.height = Math.round(size[1] * view.s); }
      if (f.box) last = f.box;
      paintFrame(c, f.frame_id, view).then((ctx) => {
        if (f.box) drawBox(ctx, f.box, view, f.state === "marked" ? MARK : HINT, f.state !== "marked", 2);
      }).catch(() => {});
      fig.tabIndex = 0;
      const open = () => { editors.set(job, { target: t.id, frame: f.frame }); renderEditor(job, t, f, size, box); };
      fig.addEventListener("click", open);
      fig.addEventListener("keydown", (ev) => { if (ev.key === "Enter" || ev.key === " ") { ev.preventDefault(); open(); } });
      strip.append(fig);
    }
    box.append(strip);
    const ed = editors.get(job);
    if (ed && ed.target === t.id) {
      const f = t.frames.find((x) => x.frame === ed.frame);
      if (f) renderEditor(job, t, f, size, box);
    }
    return box;
  }

  function renderEditor(job, t, f, size, box) {
    for (const fig of box.querySelectorAll(".thumb")) fig.classList.toggle("selected", Number(fig.dataset.frame) === f.frame);
    let ed = box.querySelector(".editor");
    if (!ed) { ed = el("div", undefined, "editor"); box.append(ed); }
    ed.replaceChildren();
    ed.dataset.frame = f.frame;
    ed.append(el("p", `Frame ${f.frame}: ${f.state === "marked" ? "your box" : f.state === "followed" ? "followed from your box" : f.state}. Drag on the picture to draw ${f.state === "unknown" ? "a box around " + t.id : "a corrected box"}.`, "hint"));
    const maxW = Math.min(960, document.querySelector("main").clientWidth - 30);
    const s = maxW / size[0], view = { x0: 0, y0: 0, s };
    const c = el("canvas", undefined, "editor-canvas"); c.width = Math.round(size[0] * s); c.height = Math.round(size[1] * s);
    const wrap = el("div", undefined, "canvas-wrap"); wrap.append(c); ed.append(wrap);
    let drawn = null;
    const paint = async () => {
      const ctx = await paintFrame(c, f.frame_id, view);
      if (f.box && !drawn) drawBox(ctx, f.box, view, f.state === "marked" ? MARK : HINT, f.state !== "marked", 2);
      if (drawn) drawBox(ctx, [Math.min(drawn[0], drawn[2]), Math.min(drawn[1], drawn[3]), Math.max(drawn[0], drawn[2]), Math.max(drawn[1], drawn[3])], view, MARK, false, 2);
    };
    paint();
    const pt = (ev) => { const r = c.getBoundingClientRect(); return [Math.min(Math.max((ev.clientX - r.left) / r.width * size[0], 0), size[0]), Math.min(Math.max((ev.clientY - r.top) / r.height * size[1], 0), size[1])]; };
    c.addEventListener("pointerdown", (ev) => { busy = true; const p = pt(ev); drawn = [p[0], p[1], p[0], p[1]]; c.setPointerCapture(ev.pointerId); paint(); });
    c.addEventListener("pointermove", (ev) => { if (!drawn || !busy) return; const p = pt(ev); drawn[2] = p[0]; drawn[3] = p[1]; paint(); });
    const up = async () => {
      if (!drawn) return;
      const b = [Math.min(drawn[0], drawn[2]), Math.min(drawn[1], drawn[3]), Math.max(drawn[0], drawn[2]), Math.max(drawn[1], drawn[3])].map((v) => Math.round(v * 10) / 10);
      drawn = null;
      if (b[2] - b[0] < 4 || b[3] - b[1] < 4) { busy = false; paint(); return; }
      message(`Following ${t.id} from your box…`, false);
      try { await call("POST", `/api/jobs/${encodeURIComponent(job)}/targets/${encodeURIComponent(t.id)}/box`, { frame: f.frame, box: b }); message("", false); }
      catch (e) { message(e.message, true); }
      busy = false; refresh(true);
    };
    c.addEventListener("pointerup", up); c.addEventListener("pointercancel", up);
    const path = (p) => `/api/jobs/${encodeURIComponent(job)}/targets/${encodeURIComponent(t.id)}/${p}`;
    const row = el("div", undefined, "buttons");
    if (f.state === "marked") row.append(button("Remove my box here", "remove-box", async () => { await call("POST", path("box"), { frame: f.frame, box: null }); refresh(true); }));
    row.append(button(f.state === "hidden" ? "Not hidden here" : "Hidden in this frame", "toggle-hidden", async () => { await call("POST", path("hidden"), { frame: f.frame, hidden: f.state !== "hidden" }); refresh(true); }));
    row.append(button("First frame here", "set-first", async () => { await call("POST", path("range"), { first: f.frame, last: t.last_frame }); refresh(true); }));
    row.append(button("Last frame here", "set-last", async () => { await call("POST", path("range"), { first: t.first_frame, last: f.frame }); refresh(true); }));
    if (t.first_frame !== null || t.last_frame !== null) row.append(button("Whole video", "clear-range", async () => { await call("POST", path("range"), { first: null, last: null }); refresh(true); }));
    row.append(button("Close", "close-editor", async () => { editors.delete(job); ed.remove(); for (const fig of box.querySelectorAll(".thumb")) fig.classList.remove("selected"); }));
    ed.append(row);
  }

  // --- submissions drawn on their frames ----------------------------------------------------
  function submissionFigure(job, s, size) {
    const fig = el("figure", undefined, s.rejected ? "submission rejected" : "submission");
    fig.dataset.id = s.id;
    const c = el("canvas"); c.width = 260; c.height = 170;
    let view;
    if (s.crop) {
      const [x0, y0, x1, y1] = s.crop, m = 0.15 * Math.max(x1 - x0, y1 - y0);
      const rx0 = Math.max(x0 - m, 0), ry0 = Math.max(y0 - m, 0), rx1 = Math.min(x1 + m, size[0]), ry1 = Math.min(y1 + m, size[1]);
      const sc = Math.min(c.width / (rx1 - rx0), c.height / (ry1 - ry0), 8);
      c.width = Math.round((rx1 - rx0) * sc); c.height = Math.round((ry1 - ry0) * sc);
      view = { x0: rx0, y0: ry0, s: sc };
    } else {
      view = { x0: 0, y0: 0, s: c.width / size[0] }; c.height = Math.round(size[1] * view.s);
    }
    paintFrame(c, s.frame_id, view).then((ctx) => {
      drawBox(ctx, s.crop, view, "#ffd60a", false, 1.5);
      for (const ln of s.lines) {
        if (!ln.points) continue;
        const [[ax, ay], [bx, by]] = ln.points.map(([x, y]) => [(x - view.x0) * view.s, (y - view.y0) * view.s]);
        ctx.strokeStyle = COLORS[ln.entry]; ctx.lineWidth = 2; ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke();
        if (ln.front_end === 0 || ln.front_end === 1) { const [fx, fy] = ln.front_end ? [bx, by] : [ax, ay]; ctx.fillStyle = "#fff"; ctx.beginPath(); ctx.arc(fx, fy, 4, 0, 2 * Math.PI); ctx.fill(); }
      }
    }).catch(() => {});
    const skips = s.lines.filter((ln) => ln.skipped).map((ln) => `${ln.entry}: ${ln.reason}`);
    const what = s.not_visible ? "not visible in this frame" : skips.length ? `skipped ${skips.join("; ")}` : "all three drawn";
    fig.append(c, el("figcaption", `${s.worker} · frame ${s.frame} · ${s.target} · ${what}${s.rejected ? ` · REJECTED: ${s.rejected}` : ""}`));
    if (!s.rejected) {
      fig.append(button("Reject", "reject", async () => {
        const reason = window.prompt(`Reject ${s.worker}'s work on frame ${s.frame} (${s.target})? It is left out of the export. Reason:`, "wrong vehicle");
        if (!reason) return;
        await call("POST", `/api/submissions/${encodeURIComponent(s.id)}/reject`, { reason });
        refresh(true);
      }));
    }
    return fig;
  }

  // --- a job -------------------------------------------------------------------------------
  async function jobData(id) {
    const q = encodeURIComponent(id);
    const [st, workers, subs, targets, left] = await Promise.all([
      get(`/api/jobs/${q}`), get(`/api/jobs/${q}/workers`), get(`/api/jobs/${q}/submissions`),
      get(`/api/jobs/${q}/targets`), get(`/api/jobs/${q}/left-out`)]);
    return { st, workers: workers.workers, subs: subs.submissions, targets: targets.targets, left: left.left_out, size: null };
  }
  function jobSection(j, d, size) {
    const { st } = d;
    const sec = el("section", undefined, "job");
    sec.id = `job-${j.id}`;
    const h = el("h2", `${j.id}: ${j.video} `);
    h.append(el("span", st.closed ? "closed" : "open", `status-pill ${st.closed ? "closed" : ""}`));
    sec.append(h);
    sec.append(el("p", `${st.done} of ${st.assigned} assignments done (${st.frames} frames x ${st.workers} workers; targets ${st.targets.join(", ")}; ${st.not_asked_absent} not asked because the vehicle is not in the frame). Source: ${j.source}.`, "summary"));
    sec.append(el("p", st.camera_line, "camera muted"));
    const actions = el("div", undefined, "buttons");
    const exp = button("Export popup.annotations/1", "primary export", () => exportJob(j.id)); actions.append(exp);
    if (!st.closed) actions.append(button("Close job", "close-job", async () => {
      if (!window.confirm(`Close ${j.id}? Workers can then submit no more work.`)) return;
      await call("POST", `/api/jobs/${encodeURIComponent(j.id)}/close`); refresh(true);
    }));
    sec.append(actions);
    sec.append(el("h3", "Targets (click a frame to draw or correct the box)"));
    for (const t of d.targets) sec.append(targetSection(j.id, t, size));
    sec.append(el("h3", "Workers"));
    sec.append(table(["worker", "done", "assigned", "last activity", "platform", "completion code", "link", ""],
      d.workers.map((w) => {
        const pw = st.per_worker[w.name] || { done: 0, assigned: 0 };
        const plat = w.platform ? Object.entries(w.platform).map(([k, v]) => `${k}=${v}`).join(" ") : "-";
        const act = w.revoked ? el("span", "revoked", "status-pill closed")
          : button("Revoke link", "revoke", async () => {
            if (!window.confirm(`Withdraw ${w.name}'s link? It takes no more work.`)) return;
            await call("POST", `/api/jobs/${encodeURIComponent(j.id)}/workers/${encodeURIComponent(w.name)}/revoke`); refresh(true);
          });
        return [w.name, pw.done, pw.assigned, ago(w.last_seen), plat, w.completion_code, el("span", w.link, "links"), act];
      })));
    sec.lastChild.className = "workers";
    sec.append(el("h3", `Submissions (${d.subs.length}; ${d.subs.filter((s) => s.rejected).length} rejected)`));
    const gal = el("div", undefined, "gallery");
    for (const s of d.subs.slice().reverse()) gal.append(submissionFigure(j.id, s, size));
    sec.append(gal);
    if (d.left.length) {
      sec.append(el("h3", `Left out of the export: ${d.left.length}`));
      const ul = el("ul", undefined, "left-out");
      for (const lo of d.left) ul.append(el("li", `${lo.worker}, frame ${lo.frame}, ${lo.target}: ${lo.why}`));
      sec.append(ul);
    }
    sec.append(el("h3", "Frames"));
    sec.append(table(["frame", "done", "assigned"], Object.entries(st.per_frame).map(([n, f]) => [n, f.done, f.assigned])));
    sec.append(el("h3", "Time per entry"));
    sec.append(table(["entry", "lines", "median s", "mean s", "entries timed"], Object.entries(st.time_per_entry).map(([e, t]) => [e, st.lines[e], t.median_s ?? "-", t.mean_s ?? "-", t.n])));
    sec.append(el("h3", `Skipped entries ("I cannot draw", "not visible"): ${st.skips.length}`));
    if (st.skips.length) {
      const t = table(["worker", "frame", "target", "entry", "reason"], st.skips.map((s) => [s.worker, s.frame, s.target, s.entry, s.reason]));
      t.className = "skips"; sec.append(t);
    }
    return sec;
  }

  const sizes = new Map();
  async function refresh(force) {
    if (!token || (busy && !force)) return;
    let jobs;
    try { jobs = (await get("/api/jobs")).jobs; } catch (e) { message(e.message, true); return; }
    if (!jobs.length) message("No jobs yet: create one with popup job create.", false);
    const box = $("jobs");
    for (const j of jobs) {
      let d;
      try { d = await jobData(j.id); } catch (e) { message(e.message, true); continue; }
      if (!sizes.has(j.id) && d.subs.length + d.targets.length) {
        const fid = d.targets.length ? d.targets[0].frames[0].frame_id : d.subs[0].frame_id;
        const im = await frameImage(fid); sizes.set(j.id, [im.naturalWidth, im.naturalHeight]);
      }
      const shown = JSON.stringify(d) + Math.floor(Date.now() / 60000); // at least once a minute ("5 min ago")
      if (!force && lastData.get(j.id) === shown) continue;
      if (busy && !force) continue;
      lastData.set(j.id, shown);
      const sec = jobSection(j, d, sizes.get(j.id) || [1242, 375]);
      const old = document.getElementById(`job-${j.id}`);
      if (old) old.replaceWith(sec); else box.append(sec);
    }
    $("refreshed").textContent = `Updated ${new Date().toLocaleTimeString()}; refreshes every ${refreshS} s.`;
  }
  async function exportJob(id) {
    try {
      const r = await fetch(`/api/jobs/${encodeURIComponent(id)}/annotations`, { headers: { Authorization: `Bearer ${token}` } });
      const doc = await r.json();
      if (!r.ok) throw new Error(doc.error || `HTTP ${r.status}`);
      const n = Number(r.headers.get("X-Popup-Left-Out") || 0);
      const blob = new Blob([JSON.stringify(doc, null, 1)], { type: "application/json" });
      const a = el("a"); a.href = URL.createObjectURL(blob); a.download = `${id}-annotations.json`;
      document.body.append(a); a.click(); a.remove();
      message(n ? `Exported ${doc.submissions.length} submissions; ${n} left out (see "Left out of the export").` : `Exported ${doc.submissions.length} submissions.`, false);
    } catch (e) { message(`Export failed: ${e.message}`, true); }
  }
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault(); token = $("token").value.trim(); sessionStorage.setItem("popup:requester", token); refresh(true);
  });
  const hash = new URLSearchParams(location.hash.slice(1));
  const m = (hash.get("token") || "").match(/^[A-Za-z0-9_-]+$/);
  refreshS = Math.max(1, Number(hash.get("refresh")) || 10);
  token = m ? m[0] : sessionStorage.getItem("popup:requester") || "";
  if (m) { sessionStorage.setItem("popup:requester", token); history.replaceState(null, "", location.pathname); }
  $("token").value = token;
  if (token) refresh(true);
  setInterval(() => { if (!document.hidden) refresh(false); }, refreshS * 1000);
  window.popupRequester = { refresh: () => refresh(true) };
})();
