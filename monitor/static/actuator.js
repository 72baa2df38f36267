// Actuator page: live charts of one actuator, a point per window as the event stream brings it.
"use strict";
(() => {
  const { el, api, status, stream, num, when } = PW;
  const SPAN_S = 600;
  const [site, actuator] = location.pathname.split("/").slice(-2).map(decodeURIComponent);
  const aid = `${site}/${actuator}`;
  const data = { t: [] };      // chart key -> values, aligned with t (seconds)
  const impacts = [];          // event times, seconds
  const charts = [];

  // Each chart: [title, [[key, label, scale, axis, colour, dash]...], optional band of (key, sigma key)]
  const CHARTS = [
    ["Temperature °C (band: ±1σ when the estimator gives it)", [["temp_c", "T", 1, "y", "#c62828"],
      ["temp_lo", "T − σ", 1, "y", "#ef9a9a"], ["temp_hi", "T + σ", 1, "y", "#ef9a9a"]], true],
    ["Time to max_temp_c (min)", [["time_to_max_temp_s", "time to limit", 1 / 60, "y", "#6a1b9a"]]],
    ["Ipp mA and Vpp V", [["ipp_a", "Ipp mA", 1e3, "y", "#1e6fd0"], ["vpp_v", "Vpp V", 1, "y2", "#2e7d32"]]],
    ["Capacitance nF and loss", [["capacitance_f", "C nF", 1e9, "y", "#00838f"], ["tan_delta", "tan δ", 1, "y2", "#ef6c00"],
      ["loss_power_w", "loss W", 1, "y2", "#8d6e63"]]],
    ["Insulation degradation (decades of leakage over baseline)", [["insulation_decades", "decades", 1, "y", "#5d4037"]]],
    ["Wear drift % and remaining life h", [["wear_drift_frac", "drift %", 100, "y", "#ad1457"],
      ["wear_remaining_life_s", "remaining life h", 1 / 3600, "y2", "#455a64"]]],
    ["Compensation: amplitude scale", [["amplitude_scale", "scale", 1, "y", "#283593"]]],
  ];

  // Impacts as vertical markers on every chart.
  const markers = { hooks: { draw: [u => {
    const { ctx, bbox } = u;
    ctx.save(); ctx.strokeStyle = "rgba(255,111,0,0.8)"; ctx.lineWidth = 1; ctx.setLineDash([]);
    for (const t of impacts) {
      const x = u.valToPos(t, "x", true);
      if (x < bbox.left || x > bbox.left + bbox.width) continue;
      ctx.beginPath(); ctx.moveTo(x, bbox.top); ctx.lineTo(x, bbox.top + bbox.height); ctx.stroke();
    }
    ctx.restore();
  }] } };

  function makeChart([title, lines, band]) {
    for (const [key] of lines) data[key] ||= [];
    const box = el("div", { class: "chart", dataset: { chart: lines[0][0], points: "0" } }, el("h3", {}, title));
    document.getElementById("charts").append(box);
    const right = lines.some(l => l[3] === "y2");
    const opts = {
      width: 540, height: 180, plugins: [markers],
      scales: { x: { time: true } },
      axes: [{}, { scale: "y", size: 60 }, ...(right ? [{ scale: "y2", side: 1, size: 60, grid: { show: false } }] : [])],
      series: [{}, ...lines.map(([key, label, , scale, stroke, dash]) =>
        ({ label, scale, stroke, dash, width: key.startsWith("temp_") && key !== "temp_c" ? 1 : 1.5,
           points: { show: false }, spanGaps: false }))],
      bands: band ? [{ series: [3, 2], fill: "rgba(198,40,40,0.12)" }] : [],
    };
    const u = new uPlot(opts, [[], ...lines.map(() => [])], box);
    charts.push({ u, lines, box });
  }

  function derived(values) {
    const t = values.temp_c, s = values.temp_rise_sigma_c;
    const has = typeof t === "number" && typeof s === "number";
    return { ...values, temp_lo: has ? t - s : null, temp_hi: has ? t + s : null };
  }

  function push(tNs, values) {
    const v = derived(values);
    data.t.push(tNs / 1e9);
    for (const { lines } of charts) for (const [key] of lines) (data[key] ||= []).push(v[key] ?? null);
    const cut = data.t[data.t.length - 1] - SPAN_S;
    let drop = 0;
    while (drop < data.t.length && data.t[drop] < cut) drop++;
    if (drop) for (const k of Object.keys(data)) data[k].splice(0, drop);
  }

  function redraw(lastNs) {
    for (const { u, lines, box } of charts) {
      u.setData([data.t, ...lines.map(([key, , scale]) => data[key].map(v => (v === null ? null : v * scale)))]);
      box.dataset.points = String(data.t.length);
      if (lastNs) box.dataset.lastTNs = String(lastNs);
    }
  }

  function facts(view) {
    const r = view.record || {}, d = view.descriptor || {}, c = view.counters || {};
    const f = (label, value) => el("div", {}, el("span", {}, label), el("b", {}, value));
    const life = r.wear_remaining_life_s;
    document.getElementById("facts").replaceChildren(
      f("temperature", num(r.temp_c) + " °C" + (typeof r.temp_rise_sigma_c === "number" ? ` ± ${num(r.temp_rise_sigma_c)}` : "")),
      f("limit", num(d.max_temp_c, 1, 0) + " °C"),
      f("time to limit", typeof r.time_to_max_temp_s === "number" ? num(r.time_to_max_temp_s / 60, 1, 1) + " min" : "not heading there"),
      f("Ipp", num(r.ipp_a, 1e3, 2) + " mA"), f("Vpp", num(r.vpp_v, 1, 0) + " V"), f("drive", num(r.drive_hz, 1, 1) + " Hz"),
      f("remaining life", typeof life === "number" ? num(life / 3600, 1, 1) + " h" : "–"),
      f("impacts", String(r.impacts_total ?? impacts.length)), f("frames", String(c.frames ?? 0)),
      f("shard", view.shard));
  }

  async function refreshAlerts() {
    const view = await api(`api/v1/actuators/${encodeURIComponent(site)}/${encodeURIComponent(actuator)}`);
    facts(view);
    const box = document.getElementById("alerts");
    box.replaceChildren(...(view.alerts.length ? [el("table", {},
      el("tr", {}, ...["severity", "rule", "state", "since", "summary", "acknowledged"].map(h => el("th", {}, h))),
      ...view.alerts.map(a => el("tr", { dataset: { fingerprint: a.fingerprint } },
        el("td", {}, el("span", { class: "badge " + (a.status === "firing" ? a.severity : "pending") }, a.severity)),
        el("td", {}, a.rule), el("td", {}, a.status), el("td", {}, when(a.starts_at_ns)),
        el("td", {}, a.annotations.summary || ""), el("td", {}, a.acked_by ? `${a.acked_by}: ${a.ack_comment || ""}` : ""))))]
      : [el("p", { class: "muted" }, "no active alerts")]));
    return view;
  }

  async function load() {
    document.getElementById("title").textContent = aid;
    document.title = `piezowatch — ${aid}`;
    CHARTS.forEach(makeChart);
    const [view, hist] = await Promise.all([refreshAlerts(),
      api(`api/v1/actuators/${encodeURIComponent(site)}/${encodeURIComponent(actuator)}/history?span_s=${SPAN_S}`)]);
    for (const e of hist.events) if (e.kind === "impact") impacts.push(e.t_ns / 1e9);
    hist.t_ns.forEach((ns, i) => push(ns, Object.fromEntries(Object.entries(hist.series).map(([k, vs]) => [k, vs[i]]))));
    redraw(hist.t_ns[hist.t_ns.length - 1]);
    status(`${hist.t_ns.length} windows of the last 10 minutes; live`);
    let pendingView = null;
    stream({ actuator: aid }, {
      window: w => {
        push(w.t_ns, w.values); redraw(w.t_ns);
        pendingView ||= setTimeout(() => { pendingView = null; refreshAlerts().catch(() => {}); }, 2000);
      },
      event: e => { if (e.kind === "impact") { impacts.push(e.t_ns / 1e9); redraw(); } },
      alert: () => refreshAlerts().catch(e => status(String(e), true)),
    });
    return view;
  }

  PW.nav("");
  load().catch(e => status(`cannot load ${aid}: ${e}`, true));
})();
