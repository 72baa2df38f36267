// piezowatch dashboard: shared helpers. Text goes in with textContent, never as HTML.
"use strict";
const PW = (() => {
  const SEVERITY = { critical: 3, warning: 2, info: 1 };
  const base = document.querySelector("base")?.href || (location.origin + "/");

  function el(tag, attrs = {}, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === undefined || v === null) continue;
      if (k === "class") e.className = v;
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else if (k === "dataset") Object.assign(e.dataset, v);
      else e.setAttribute(k, v);
    }
    for (const c of children.flat()) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
    return e;
  }

  function token() { return sessionStorage.getItem("piezowatch-token") || ""; }
  function setToken(t) { t ? sessionStorage.setItem("piezowatch-token", t) : sessionStorage.removeItem("piezowatch-token"); }

  async function api(path, opts = {}) {
    const headers = { "accept": "application/json", ...(opts.headers || {}) };
    if (opts.body !== undefined) headers["content-type"] = "application/json";
    if (opts.method && opts.method !== "GET" && token()) headers["authorization"] = "Bearer " + token();
    const r = await fetch(new URL(path, base), { ...opts, headers,
                                                 body: opts.body === undefined ? undefined : JSON.stringify(opts.body) });
    const text = await r.text();
    const data = text ? JSON.parse(text) : null;
    if (!r.ok) throw new Error(`${r.status}: ${(data && data.detail && JSON.stringify(data.detail)) || r.statusText}`);
    return data;
  }

  function status(text, error = false) {
    const s = document.getElementById("status");
    if (s) { s.textContent = text; s.classList.toggle("error", error); }
  }

  // Server-sent events; the browser reconnects by itself (the stream says retry: 2000).
  function stream(params, handlers) {
    const url = new URL("api/v1/stream", base);
    for (const [k, v] of Object.entries(params)) if (v) url.searchParams.set(k, v);
    const es = new EventSource(url);
    for (const [type, fn] of Object.entries(handlers)) es.addEventListener(type, ev => fn(JSON.parse(ev.data)));
    es.onerror = () => status("live stream interrupted, reconnecting…", true);
    es.onopen = () => status("live");
    return es;
  }

  // The worst active alert decides a tile's colour: firing by severity, then pending.
  function worst(alerts) {
    let best = "ok", rank = 0;
    for (const a of alerts) {
      const r = a.status === "firing" ? 10 + (SEVERITY[a.severity] || 0) : 1;
      if (r > rank) { rank = r; best = a.status === "firing" ? (SEVERITY[a.severity] ? a.severity : "warning") : "pending"; }
    }
    return best;
  }

  const num = (v, scale = 1, digits = 1) => (typeof v === "number" && isFinite(v) ? (v * scale).toFixed(digits) : "–");
  const when = ns => (ns ? new Date(ns / 1e6).toLocaleString() : "");
  const aidOf = labels => `${labels.site}/${labels.actuator}`;
  const link = aid => new URL("actuator/" + aid.split("/").map(encodeURIComponent).join("/"), base).href;

  function nav(here) {
    const h = el("header", {}, el("span", { class: "brand" }, "piezowatch"),
      ...[["fleet", ""], ["alerts", "alerts"]].map(([name, href]) =>
        el("a", { href: new URL(href, base).href, class: name === here ? "here" : null }, name)),
      el("a", { href: new URL("docs", base).href }, "API"));
    document.body.prepend(h);
  }

  return { el, api, status, stream, worst, num, when, aidOf, link, nav, token, setToken, base };
})();
