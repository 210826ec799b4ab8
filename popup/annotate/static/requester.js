// Popup requester page: job progress (frames x workers done, skips, time per entry), worker links, export.
// Everything from the server is inserted with textContent, never as HTML.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const el = (tag, text, cls) => { const e = document.createElement(tag); if (text !== undefined) e.textContent = String(text); if (cls) e.className = cls; return e; };
  let token = "";

  function message(text, isError) {
    const m = $("message"); m.textContent = text; m.classList.toggle("error", !!isError); m.classList.toggle("hidden", !text);
  }
  async function get(path) {
    const r = await fetch(path, { headers: { Authorization: `Bearer ${token}` } });
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.error || `HTTP ${r.status}`);
    return data;
  }
  function table(headers, rows) {
    const t = el("table"), head = el("tr");
    for (const h of headers) head.append(el("th", h));
    t.append(head);
    for (const row of rows) { const tr = el("tr"); for (const v of row) tr.append(el("td", v)); t.append(tr); }
    return t;
  }
  async function showJobs() {
    const box = $("jobs");
    box.replaceChildren();
    let jobs;
    try { jobs = (await get("/api/jobs")).jobs; } catch (e) { message(e.message, true); return; }
    message(jobs.length ? "" : "No jobs yet: create one with popup job create.", false);
    for (const j of jobs) {
      const st = await get(`/api/jobs/${encodeURIComponent(j.id)}`);
      const sec = el("section", undefined, "job");
      sec.id = `job-${j.id}`;
      sec.append(el("h2", `${j.id}: ${j.video}`));
      sec.append(el("p", `${st.done} of ${st.assigned} assignments done (${st.frames} frames x ${st.workers} workers; targets ${st.targets.join(", ")}). Source: ${j.source}.`, "summary"));
      const exp = el("button", "Export popup.annotations/1", "primary");
      exp.type = "button"; exp.className = "primary export";
      exp.addEventListener("click", () => exportJob(j.id));
      sec.append(exp);
      sec.append(el("h3", "Workers"));
      sec.append(table(["worker", "done", "assigned"], Object.entries(st.per_worker).map(([n, w]) => [n, w.done, w.assigned])));
      sec.append(el("h3", "Frames"));
      sec.append(table(["frame", "done", "assigned"], Object.entries(st.per_frame).map(([n, f]) => [n, f.done, f.assigned])));
      sec.append(el("h3", "Time per entry"));
      sec.append(table(["entry", "lines", "median s", "mean s", "entries timed"], Object.entries(st.time_per_entry).map(([e, t]) => [e, st.lines[e], t.median_s ?? "-", t.mean_s ?? "-", t.n])));
      sec.append(el("h3", `Skipped entries ("I cannot draw"): ${st.skips.length}`));
      if (st.skips.length) {
        const t = table(["worker", "frame", "target", "entry", "reason"], st.skips.map((s) => [s.worker, s.frame, s.target, s.entry, s.reason]));
        t.className = "skips"; sec.append(t);
      }
      const links = el("details"); links.append(el("summary", "Worker links"));
      const ul = el("ul", undefined, "links");
      for (const w of (await get(`/api/jobs/${encodeURIComponent(j.id)}/workers`)).workers) ul.append(el("li", `${w.name}: ${w.link}`));
      links.append(ul); sec.append(links);
      box.append(sec);
    }
  }
  async function exportJob(id) {
    try {
      const doc = await get(`/api/jobs/${encodeURIComponent(id)}/annotations`);
      const blob = new Blob([JSON.stringify(doc, null, 1)], { type: "application/json" });
      const a = el("a"); a.href = URL.createObjectURL(blob); a.download = `${id}-annotations.json`;
      document.body.append(a); a.click(); a.remove();
    } catch (e) { message(`Export failed: ${e.message}`, true); }
  }
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault(); token = $("token").value.trim(); sessionStorage.setItem("popup:requester", token); showJobs();
  });
  const m = location.hash.match(/token=([A-Za-z0-9_-]+)/);
  token = m ? m[1] : sessionStorage.getItem("popup:requester") || "";
  if (m) { sessionStorage.setItem("popup:requester", token); history.replaceState(null, "", location.pathname); }
  $("token").value = token;
  if (token) showJobs();
})();
