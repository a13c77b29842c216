/* avln run page: draws AVLN_RUN (inline) and the episode chunks (data/ep_<k>.js, loaded on demand by
   <script> tags, which browsers allow on file:// where fetch() is blocked). State lives in the URL hash:
   #ep=<episode id>&m=<method>&step=<n>. */
(function () {
  "use strict";
  const R = window.AVLN_RUN;
  const STATUS = ["full", "exited", "cached", "masked"];
  const PAL = R.palette.status;
  const chunks = {}, waiting = {};
  const epIndex = {};
  R.episodes.forEach((e, i) => { epIndex[e[0]] = i; });
  const state = { ep: null, m: null, step: 0 };

  function el(tag, attrs, ...kids) {
    const n = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") n.className = v; else if (k === "text") n.textContent = v;
      else if (k.startsWith("on")) n.addEventListener(k.slice(2), v); else n.setAttribute(k, v);
    }
    for (const k of kids) if (k != null) n.append(k);
    return n;
  }
  function svg(tag, attrs) {
    const n = document.createElementNS("http://www.w3.org/2000/svg", tag);
    for (const [k, v] of Object.entries(attrs || {})) n.setAttribute(k, v);
    return n;
  }
  function fmt(v, d) {
    if (v === null || v === undefined) return "-";
    if (typeof v !== "number") return String(v);
    return d === null ? String(v) : v.toFixed(d);
  }
  function methodColour(label) { return R.palette.methods[R.labels.indexOf(label) % R.palette.methods.length]; }

  /* ---------------------------------------------------------------- run table (sortable) */
  function drawTable() {
    const t = document.getElementById("runtable");
    const cols = R.table.columns;
    let rows = R.table.rows.map((r, i) => ({ r, i }));
    let sortKey = -1, asc = true;
    function render() {
      t.replaceChildren();
      const head = el("tr");
      cols.forEach((c, j) => {
        const th = el("th", { text: c[1], "data-col": c[0],
          class: j === sortKey ? (asc ? "sorted-asc" : "sorted-desc") : "" });
        th.addEventListener("click", () => {
          asc = sortKey === j ? !asc : true; sortKey = j;
          rows.sort((a, b) => {
            const x = a.r[j], y = b.r[j];
            if (x === y) return a.i - b.i;
            if (x === null) return 1; if (y === null) return -1;
            return (x < y ? -1 : 1) * (asc ? 1 : -1);
          });
          render();
        });
        head.append(th);
      });
      t.append(head);
      for (const { r } of rows) t.append(el("tr", {}, ...r.map((v, j) => el("td", { text: fmt(v, cols[j][2]) }))));
    }
    render();
  }

  /* ---------------------------------------------------------------- SR vs GMACs */
  function drawPlot() {
    const P = R.plot, s = document.getElementById("plot");
    if (!P.length) { s.replaceWith(el("p", { class: "note", text: "no SR/GMACs to plot" })); return; }
    const W = 560, H = 360, L = 56, B = 40, T = 14, Rm = 14;
    const xs = P.map(p => p.GMACs), ys = P.flatMap(p => [p.SR, p.lo ?? p.SR, p.hi ?? p.SR]);
    let x0 = 0, x1 = Math.max(...xs) * 1.08 || 1;
    let y0 = Math.min(...ys), y1 = Math.max(...ys); const pad = Math.max(1, (y1 - y0) * 0.1); y0 -= pad; y1 += pad;
    const X = v => L + (v - x0) / (x1 - x0) * (W - L - Rm), Y = v => H - B - (v - y0) / (y1 - y0) * (H - B - T);
    s.setAttribute("viewBox", `0 0 ${W} ${H}`); s.setAttribute("width", W); s.setAttribute("height", H);
    s.append(svg("rect", { x: L, y: T, width: W - L - Rm, height: H - B - T, fill: "none", stroke: "#999" }));
    for (let i = 0; i <= 5; i++) {
      const gx = x0 + (x1 - x0) * i / 5, gy = y0 + (y1 - y0) * i / 5;
      s.append(svg("line", { x1: X(gx), x2: X(gx), y1: H - B, y2: H - B + 4, stroke: "#555" }));
      const tx = svg("text", { x: X(gx), y: H - B + 15, "text-anchor": "middle", "font-size": 10 }); tx.textContent = gx.toFixed(1); s.append(tx);
      s.append(svg("line", { x1: L - 4, x2: L, y1: Y(gy), y2: Y(gy), stroke: "#555" }));
      const ty = svg("text", { x: L - 6, y: Y(gy) + 3, "text-anchor": "end", "font-size": 10 }); ty.textContent = gy.toFixed(1); s.append(ty);
    }
    const xl = svg("text", { x: (L + W) / 2, y: H - 6, "text-anchor": "middle", "font-size": 11 });
    xl.textContent = "GMACs per trajectory (paper convention)"; s.append(xl);
    const yl = svg("text", { x: 12, y: (T + H - B) / 2, "text-anchor": "middle", "font-size": 11,
      transform: `rotate(-90 12 ${(T + H - B) / 2})` });
    yl.textContent = "SR (%), bars: 95% interval"; s.append(yl);
    const front = P.filter(p => p.frontier).sort((a, b) => a.GMACs - b.GMACs);
    if (front.length > 1) s.append(svg("polyline", { points: front.map(p => `${X(p.GMACs)},${Y(p.SR)}`).join(" "),
      fill: "none", stroke: "#777", "stroke-width": 1.5, "stroke-dasharray": "5 3", class: "frontier" }));
    // labels alternate above and below their points in GMACs order, so neighbours do not overprint
    const order = P.map((p, i) => i).filter(i => P[i].text).sort((a, b) => P[a].GMACs - P[b].GMACs);
    const below = new Set(order.filter((_, k) => k % 2 === 1));
    P.forEach((p, i) => {
      const c = methodColour(p.label), g = svg("g", { class: "point", "data-label": p.label });
      if (p.lo !== null) g.append(svg("line", { x1: X(p.GMACs), x2: X(p.GMACs), y1: Y(p.lo), y2: Y(p.hi), stroke: c, "stroke-width": 1.5 }));
      g.append(svg("circle", { cx: X(p.GMACs), cy: Y(p.SR), r: p.frontier ? 5 : 4, fill: p.frontier ? c : "#fff", stroke: c, "stroke-width": 2 }));
      if (p.text) {
        const t = svg("text", { x: X(p.GMACs) + 7, y: Y(p.SR) + (below.has(i) ? 14 : -6), "font-size": 10, fill: "#222" });
        t.textContent = p.text; g.append(t);
      }
      const tip = svg("title", {}); tip.textContent = `${p.label}: SR ${p.SR.toFixed(1)} [${fmt(p.lo, 1)}, ${fmt(p.hi, 1)}]` +
        `${p.paired ? " (paired vs base)" : ""}, ${p.GMACs.toFixed(2)} GMACs${p.frontier ? ", on the frontier" : ""}`;
      g.append(tip); s.append(g);
    });
  }

  /* ---------------------------------------------------------------- paired differences, discordant lists */
  function drawPaired() {
    const t = document.getElementById("pairedtable");
    if (!R.paired.length) { t.replaceWith(el("p", { class: "note", text: "no paired comparison (the run has no base)" })); return; }
    const metrics = [...new Set(R.paired.flatMap(p => Object.keys(p).filter(k => k !== "label")))];
    t.append(el("tr", {}, el("th", { text: "method" }), ...metrics.map(m => el("th", { text: `${m} - base [95% CI]` })),
      el("th", { text: "McNemar p (SR)" }), el("th", { text: "discordant (SR)" })));
    for (const p of R.paired) {
      t.append(el("tr", {}, el("td", { text: p.label }), ...metrics.map(m => {
        const d = p[m]; return el("td", { text: d ? `${fmt(d.diff, 1)} [${fmt(d.ci_low, 1)}, ${fmt(d.ci_high, 1)}]` : "-" });
      }), el("td", { text: p.SR && p.SR.mcnemar_p !== undefined ? p.SR.mcnemar_p.toPrecision(3) : "-" }),
      el("td", { text: p.SR && p.SR.discordant !== undefined ? String(p.SR.discordant) : "-" })));
    }
  }
  function esc(s) { return String(s).replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
  function epLinkHtml(id, body) { return `<a class="ep-link" data-ep="${esc(id)}">${body === undefined ? esc(id) : body}</a>`; }
  function epLink(id) { const a = el("a", { class: "ep-link", "data-ep": id, text: id }); return a; }
  document.addEventListener("click", e => {  // every episode link, wherever it is (lists are long: one handler)
    const a = e.target.closest && e.target.closest("a.ep-link");
    if (a) go({ ep: a.dataset.ep, step: 0 });
  });
  function drawDiscordant() {
    const d = document.getElementById("discordant");
    const labels = Object.keys(R.discordant);
    if (!labels.length) { d.append(el("p", { class: "note", text: "no discordant pairs without base" })); return; }
    for (const label of labels) {
      const x = R.discordant[label];
      for (const kind of ["lost", "gained"]) {
        const ids = x[kind];
        // collapsed: long lists are laid out only when opened
        const line = el("details", { class: "disc", "data-method": label, "data-kind": kind });
        line.innerHTML = `<summary><b>${esc(label)} ${kind} ${ids.length}</b></summary>` + (ids.length ? ids.map(id =>
          id in epIndex ? epLinkHtml(id) : `<span class="note">${esc(id)} </span>`).join("") : '<span class="note">none</span>');
        d.append(line);
      }
    }
  }

  /* ---------------------------------------------------------------- episode list */
  function drawList() {
    const sel = document.getElementById("method");
    R.labels.filter(l => l !== R.base).forEach(l => sel.append(el("option", { value: l, text: l })));
    if (!sel.options.length) R.labels.forEach(l => sel.append(el("option", { value: l, text: l })));
    sel.addEventListener("change", () => go({ m: sel.value }));
    document.getElementById("filter").addEventListener("change", renderList);
  }
  function renderList() {
    const box = document.getElementById("eplist"), f = document.getElementById("filter").value;
    const m = state.m, mi = R.labels.indexOf(m), bi = R.labels.indexOf(R.base);
    const parts = [];
    for (const [id, , , sr] of R.episodes) {
      if (f !== "all" && bi >= 0 && mi >= 0) {
        const b = sr[bi], o = sr[mi];
        if (f === "lost" && !(b === "1" && o === "0")) continue;
        if (f === "gained" && !(b === "0" && o === "1")) continue;
        if (f === "differ" && b === o) continue;
      }
      // success / failure per method in table order, as text (one node per row: the list holds every episode)
      const marks = [...sr].map(c => c === "1" ? "\u25CF" : c === "0" ? "\u25CB" : "-").join("");
      parts.push(epLinkHtml(id, `${esc(id)} ${marks}`));
    }
    box.innerHTML = parts.join("");
    markCurrent();
  }
  function markCurrent() {
    const box = document.getElementById("eplist");
    box.querySelectorAll("a.current").forEach(a => a.classList.remove("current"));
    const a = state.ep === null ? null : box.querySelector(`a[data-ep="${CSS.escape(state.ep)}"]`);
    if (a) a.classList.add("current");
  }

  /* ---------------------------------------------------------------- chunks */
  window.AVLN = {
    chunk(k, data) { chunks[k] = data; (waiting[k] || []).forEach(f => f(data)); delete waiting[k]; },
  };
  function loadChunk(k) {
    return new Promise(resolve => {
      if (chunks[k]) return resolve(chunks[k]);
      if (!waiting[k]) {
        waiting[k] = [];
        document.head.append(el("script", { src: `data/ep_${k}.js` }));
      }
      waiting[k].push(resolve);
    });
  }

  /* ---------------------------------------------------------------- episode view */
  function spriteUrl(si, ni) { return `thumbs/${si}/${ni}.jpg`; }
  function cellFor(run, stepIdx, v, navSet, si) {
    const step = run.steps[stepIdx], st = STATUS[+step.s[v]];
    const c = el("div", { class: `cell st-${st}`, "data-status": st, "data-view": v });
    c.style.borderColor = PAL[st];
    const node = run.obs[stepIdx];
    if (R.thumbs && node >= 0) {
      const row = 2 - Math.floor(v / 12), col = v % 12, T = R.thumb;
      c.style.backgroundImage = `url(${spriteUrl(si, node)})`;
      c.style.backgroundPosition = `${-col * T - 3}px ${-row * T - 3}px`;
    } else {
      c.style.backgroundColor = PAL[st];
    }
    let tip = `view ${v} (heading ${(v % 12) * 30}\u00B0, elevation ${[-30, 0, 30][Math.floor(v / 12)]}\u00B0): ${st}`;
    if (navSet && navSet.has(v)) { c.classList.add("nav"); tip += ", navigable"; }
    if (st === "exited") {
      let k = 0; for (let u = 0; u < v; u++) if (step.s[u] === "1") k++;
      const L = step.x[k];
      c.append(el("span", { class: "tag", text: L == null ? "L?" : `L${L}` }));
      tip += ` at layer ${L == null ? "?" : L}`;
    } else if (st === "cached") {
      const h = step.h.find(h => h[0] === v) || [v, -1, -1, null];
      const [, ss, sv, fid] = h;
      c.append(el("span", { class: "tag", text: fid == null ? "C" : fid.toFixed(2) }));
      if (ss >= 0) {
        const srcNode = run.obs[ss];
        tip += `, served from step ${ss} (viewpoint ${nodeName(si, srcNode)}) view ${sv}`;
        if (R.thumbs && srcNode >= 0) {
          const row = 2 - Math.floor(sv / 12), col = sv % 12, S = 18, T = R.thumb;
          const src = el("div", { class: "src" });
          src.style.backgroundImage = `url(${spriteUrl(si, srcNode)})`;
          src.style.backgroundSize = `${12 * S}px ${3 * S}px`;
          src.style.backgroundPosition = `${-col * S}px ${-row * S}px`;
          c.append(src);
        }
      }
      if (fid != null) tip += `, fidelity (cosine to its own embedding) ${fid.toFixed(3)}`;
    } else if (st === "masked") {
      c.append(el("div", { class: "shade" }));
    }
    c.title = tip;
    return c;
  }
  function nodeName(si, n) { const s = R.scans[si]; return n >= 0 && s.ids ? s.ids[n] : "?"; }

  function drawColumn(ep, label, si, isDiverge) {
    const run = ep.runs[label], col = el("div", { class: "col", "data-method": label });
    if (!run) { col.append(el("p", { class: "note", text: `${label}: not in this run` })); return col; }
    const m = run.m, sr = m.SR === undefined ? "" : (m.SR >= 0.5 ? "success" : "failure");
    col.append(el("h3", { text: `${label}: ${sr}, ${run.obs.length} steps, ${fmt(run.gmacs, 2)} GMACs, NE ${fmt(m.NE, 2)} m` }));
    if (isDiverge) col.classList.add("diverge-here");
    if (!run.steps) { col.append(el("p", { class: "note", text: "per-step view statuses not recorded in this run's episodes.jsonl" })); return col; }
    const i = state.step;
    if (i >= run.steps.length) { col.append(el("div", { class: "ended", text: `stopped after ${run.steps.length} steps` })); return col; }
    const S = R.scans[si], node = run.obs[i];
    const navSet = S.nav && node >= 0 ? new Set(S.nav[node]) : null;
    const g = el("div", { class: "grid", "data-method": label, "data-step": i });
    for (let r = 2; r >= 0; r--) for (let h = 0; h < 12; h++) g.append(cellFor(run, i, r * 12 + h, navSet, si));
    col.append(el("div", { class: "meta", text: `step ${i} at ${nodeName(si, node)}; action: ${run.act[i] || "-"}` }), g);
    return col;
  }

  function drawMap(ep, si, labels) {
    const box = document.getElementById("mapbox"); box.replaceChildren();
    const S = R.scans[si];
    if (!S.xy) { box.append(el("p", { class: "note", text: "no graph positions for this scan" })); return; }
    let [x0, y0, x1, y1] = S.extent;
    const MW = Math.min(420, Math.round(560 * (x1 - x0) / (y1 - y0)));
    const s = svg("svg", { id: "map", viewBox: `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`, width: MW,
      height: Math.round(MW * (y1 - y0) / (x1 - x0)) });
    if (S.plan) s.append(svg("image", { href: S.plan, x: x0, y: -y1, width: x1 - x0, height: y1 - y0, preserveAspectRatio: "none" }));
    const P = n => S.xy[n], w = (x1 - x0) / MW;
    for (const [a, b] of S.edges) s.append(svg("line", { x1: P(a)[0], y1: -P(a)[1], x2: P(b)[0], y2: -P(b)[1], stroke: "#9ab", "stroke-width": w }));
    S.xy.forEach(p => s.append(svg("circle", { cx: p[0], cy: -p[1], r: 2 * w, fill: "#9ab" })));
    labels.forEach((label, k) => {
      const run = ep.runs[label]; if (!run) return;
      const off = (k - (labels.length - 1) / 2) * 3 * w, c = methodColour(label);
      const pts = run.traj.filter(n => n >= 0).map(n => `${P(n)[0] + off},${-P(n)[1] + off}`).join(" ");
      const main = label === R.base || label === state.m;
      s.append(svg("polyline", { points: pts, fill: "none", stroke: c, "stroke-width": (main ? 3.5 : 1.5) * w,
        "stroke-opacity": main ? 0.95 : 0.55, class: "traj", "data-method": label }));
      const n = run.obs[Math.min(state.step, run.obs.length - 1)];
      if (main && n >= 0) s.append(svg("circle", { cx: P(n)[0] + off, cy: -P(n)[1] + off, r: 6 * w, fill: "none", stroke: c, "stroke-width": 2.5 * w }));
    });
    if (ep.path.length && ep.path[0] >= 0) s.append(svg("circle", { cx: P(ep.path[0])[0], cy: -P(ep.path[0])[1], r: 5 * w, fill: "#000", class: "start" }));
    for (const g of ep.goal) if (g >= 0) {
      const [gx, gy] = P(g), r = 9 * w, pts = [];
      for (let i = 0; i < 10; i++) { const a = Math.PI / 2 + i * Math.PI / 5, q = i % 2 ? r * 0.45 : r; pts.push(`${gx + q * Math.cos(a)},${-gy - q * Math.sin(a)}`); }
      s.append(svg("polygon", { points: pts.join(" "), fill: "#F0E442", stroke: "#000", "stroke-width": w, class: "goal" }));
    }
    const leg = el("div", { class: "legend" });
    labels.forEach(l => { if (ep.runs[l]) { const sw = el("span", { class: "sw" }); sw.style.borderColor = methodColour(l); sw.style.background = methodColour(l); leg.append(sw, l); } });
    leg.append(el("span", { text: " \u00A0 \u2605 goal \u00A0 \u25CF start" }));
    box.append(s, leg);
  }

  async function drawEpisode() {
    const box = document.getElementById("episode");
    if (state.ep === null || !(state.ep in epIndex)) { box.dataset.ready = "none"; return; }
    const entry = R.episodes[epIndex[state.ep]], data = await loadChunk(entry[2]);
    const ep = data[state.ep], si = entry[1];
    const base = R.base || R.labels[0], other = state.m;
    const runs = [base, other].map(l => ep.runs[l]).filter(Boolean);
    const nsteps = Math.max(1, ...runs.map(r => r.obs.length));
    state.step = Math.max(0, Math.min(state.step, nsteps - 1));
    document.getElementById("ep-title").textContent = `episode ${ep.id} (scan ${ep.scan})`;
    document.getElementById("instruction").textContent = ep.instruction || "(instruction not available: the run's dataset was not found)";
    const diff = other !== base ? ep.first_diff[other] : null;
    const bar = document.getElementById("steps"); bar.replaceChildren(el("span", { text: "step: " }));
    for (let i = 0; i < nsteps; i++) {
      const b = el("button", { class: "step", "data-step": i, text: String(i) });
      if (i === state.step) b.classList.add("current");
      if (diff !== null && diff !== undefined && i === diff) { b.classList.add("diverge"); b.title = `${base} and ${other} first differ here`; }
      b.addEventListener("click", () => go({ step: i }));
      bar.append(b);
    }
    bar.append(el("span", { class: "meta", text: diff === null || diff === undefined ? `  ${base} and ${other} take the same steps` : `  first difference at step ${diff}` }));
    drawMap(ep, si, R.labels);
    const cols = document.getElementById("cols"); cols.replaceChildren();
    const atDiff = diff !== null && diff !== undefined && state.step === diff;
    cols.append(drawColumn(ep, base, si, atDiff));
    if (other !== base) cols.append(drawColumn(ep, other, si, atDiff));
    drawAnalysis(ep.id);
    markCurrent();
    box.dataset.ready = `${state.ep}|${state.m}|${state.step}`;
    if (window.AVLN_FIRST_MS === undefined) window.AVLN_FIRST_MS = performance.now();  // load time, measured
  }

  /* ---------------------------------------------------------------- information loss (--analysis) */
  function drawAnalysis(id) {
    const box = document.getElementById("analysis"); box.replaceChildren();
    const A = (R.analysis || {})[id];
    if (!A) {
      const some = Object.keys(R.analysis || {});
      if (some.length) { const p = el("p", { class: "note", text: "information-loss analysis for: " }); some.forEach(e => p.append(epLink(e))); box.append(p); }
      return;
    }
    box.append(el("h3", { text: "Information loss at the first step (avln report --analysis)" }));
    if (A.deltas.length) {
      const t = el("table", { class: "data", id: "deltas" });
      t.append(el("tr", {}, ...["method", "visual L2 (rel.)", "language L2 (rel.)", "history L2 (rel.)"].map(h => el("th", { text: h }))));
      for (const d of A.deltas) t.append(el("tr", {}, el("td", { text: d.label }),
        ...["visual", "language", "history"].map(k => el("td", { text: `${d[k].toFixed(3)} (${(100 * d[k + "_rel"]).toFixed(1)}%)` }))));
      box.append(el("div", { class: "meta", text: "the agent's embeddings against base's: mean L2 distance per token (relative to base's mean norm); visual: the 36 view tokens, language: the instruction's states, history: the history summary token after the cross-modal layers" }), t);
    }
    if (A.attention.length) {
      box.append(el("div", { class: "meta", text: "CLS attention over the patches (mean over heads): the view | at its exit layer | at full depth" }));
      const row = el("div", { class: "row" });
      for (const a of A.attention) row.append(el("figure", {}, el("img", { src: a.img, alt: `${a.label} view ${a.view}` }),
        el("figcaption", { text: `${a.label}: view ${a.view}, exit layer ${a.layer} of ${a.depth}` })));
      box.append(row);
    }
  }

  /* ---------------------------------------------------------------- state in the hash */
  function readHash() {
    const q = new URLSearchParams(location.hash.slice(1));
    state.ep = q.get("ep") ?? (R.episodes.length ? R.episodes[0][0] : null);
    const m = q.get("m");
    const sel = document.getElementById("method");
    state.m = m && R.labels.includes(m) ? m : (sel.value || R.labels[0]);
    sel.value = state.m;
    state.step = parseInt(q.get("step") || "0", 10) || 0;
  }
  function go(change) {
    const next = { ...state, ...change };
    const q = new URLSearchParams({ ep: next.ep ?? "", m: next.m ?? "", step: String(next.step) });
    location.hash = q.toString();
  }
  window.addEventListener("hashchange", () => { const m = state.m; readHash(); if (m !== state.m) renderList(); drawEpisode(); });

  function legend() {
    const l = document.getElementById("status-legend");
    const names = { full: "full depth", exited: "exited at layer L", cached: "served from the cache (inset: the served view; number: fidelity)", masked: "masked (k-extension)" };
    STATUS.forEach(s => { const sw = el("span", { class: "sw" }); sw.style.borderColor = PAL[s]; l.append(sw, names[s]); });
    l.append(el("span", { text: "   \u25E5 navigable view" }));
  }

  drawTable(); drawPlot(); drawPaired(); drawDiscordant(); legend(); drawList();
  readHash(); renderList(); drawEpisode();
  document.body.dataset.loaded = "1";
})();
