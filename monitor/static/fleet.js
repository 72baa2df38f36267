// Fleet page: a tile per actuator, coloured by its worst active alert, with sparklines of
// temperature and Ipp over the last 10 minutes, fed live by the event stream.
"use strict";
(() => {
  const { el, api, status, stream, worst, num, aidOf, link } = PW;
  const SPAN_S = 600, SILENT_S = 10;
  const tiles = new Map();   // aid -> {node, t: [], temp: [], ipp: [], charts, alerts, lastWall}
  let alerts = [], loading = null;

  function spark(node, colour) {
    return new uPlot({ width: 180, height: 34, cursor: { show: false }, legend: { show: false },
                       select: { show: false }, axes: [{ show: false }, { show: false }],
                       scales: { x: { time: false } },
                       series: [{}, { stroke: colour, width: 1.5, points: { show: false } }] }, [[], []], node);
  }

  function makeTile(a) {
    const aid = `${a.site}/${a.actuator}`;
    const tempBox = el("div"), ippBox = el("div");
    const now = el("div", { class: "now" });
    const alertsLine = el("div", { class: "alerts" });
    const node = el("a", { class: "tile", href: link(aid), dataset: { actuator: aid, site: a.site, state: "ok" } },
      el("div", { class: "head" }, el("span", { class: "name" }, aid), el("span", { class: "shard" }, "shard " + a.shard)),
      now,
      el("div", { class: "spark" }, el("span", { class: "lbl" }, "T °C"), tempBox),
      el("div", { class: "spark" }, el("span", { class: "lbl" }, "Ipp mA"), ippBox),
      alertsLine);
    const t = { node, now, alertsLine, t: [], temp: [], ipp: [], lastWall: Date.now(), site: a.site };
    document.getElementById("tiles").append(node);
    t.charts = [spark(tempBox, "#c62828"), spark(ippBox, "#1e6fd0")];
    tiles.set(aid, t);
    return t;
  }

  function draw(t) {
    t.charts[0].setData([t.t, t.temp]);
    t.charts[1].setData([t.t, t.ipp]);
    const i = t.t.length - 1;
    t.now.replaceChildren(el("span", {}, num(t.temp[i], 1, 1) + " °C"), el("span", {}, num(t.ipp[i], 1e3, 2) + " mA"));
    t.node.dataset.points = String(t.t.length);
  }

  function add(t, tNs, temp, ipp) {
    t.t.push(tNs / 1e9); t.temp.push(temp); t.ipp.push(ipp);
    const cut = t.t[t.t.length - 1] - SPAN_S;
    while (t.t.length && t.t[0] < cut) { t.t.shift(); t.temp.shift(); t.ipp.shift(); }
  }

  function colour() {
    const byAid = {};
    for (const a of alerts) (byAid[aidOf(a.labels)] ||= []).push(a);
    for (const [aid, t] of tiles) {
      const mine = byAid[aid] || [];
      let state = worst(mine);
      if (state === "ok" && Date.now() - t.lastWall > SILENT_S * 1000) state = "silent";
      t.node.dataset.state = state;
      t.alertsLine.textContent = mine.length ? mine.map(a => `${a.rule} (${a.status})`).join(", ") : "no active alerts";
    }
    filter();
  }

  function filter() {
    const site = document.getElementById("site").value, state = document.getElementById("state").value;
    let shown = 0;
    for (const t of tiles.values()) {
      const show = (!site || t.site === site) && (!state || t.node.dataset.state === state);
      t.node.hidden = !show; shown += show;
    }
    document.getElementById("count").textContent = `${shown} of ${tiles.size} actuators`;
  }

  async function load() {
    const [acts, hist] = await Promise.all([api("api/v1/actuators"), api("api/v1/history?keys=temp_c,ipp_a&span_s=600")]);
    alerts = await api("api/v1/alerts?state=active");
    for (const a of acts) {
      const aid = `${a.site}/${a.actuator}`;
      const t = tiles.get(aid) || makeTile(a);
      const h = hist[aid];
      if (h && !t.t.length) h.t_ns.forEach((ns, i) => add(t, ns, h.series.temp_c[i], h.series.ipp_a[i]));
      if (a.last_rx_wall_ns) t.lastWall = a.last_rx_wall_ns / 1e6;
      draw(t);
    }
    const sites = [...new Set(acts.map(a => a.site))].sort();
    const sel = document.getElementById("site");
    for (const s of sites) if (![...sel.options].some(o => o.value === s)) sel.append(el("option", { value: s }, s));
    colour();
    status(`${acts.length} actuators, ${alerts.length} active alerts`);
  }

  async function refreshAlerts() { alerts = await api("api/v1/alerts?state=active"); colour(); }

  document.getElementById("site").addEventListener("change", filter);
  document.getElementById("state").addEventListener("change", filter);
  PW.nav("fleet");
  load().then(() => {
    stream({}, {
      window: w => {
        const t = tiles.get(w.actuator);
        if (!t) { loading ||= load().finally(() => { loading = null; }); return; }
        add(t, w.t_ns, w.values.temp_c, w.values.ipp_a);
        t.lastWall = Date.now();
        draw(t);
      },
      alert: () => refreshAlerts().catch(e => status(String(e), true)),
    });
    setInterval(colour, 5000);  // only re-judges "silent" from the times already held
  }).catch(e => status("monitor unreachable: " + e, true));
})();
