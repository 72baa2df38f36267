// Alerts page: active alerts and their history; acknowledge and silence through the API.
"use strict";
(() => {
  const { el, api, status, stream, when, aidOf, link } = PW;
  const names = {};   // fingerprint -> "rule site/actuator", for the history table

  function ackForm(a) {
    const who = el("input", { placeholder: "who", required: "", size: 7, name: "who" });
    const comment = el("input", { placeholder: "comment", size: 14, name: "comment" });
    return el("form", { class: "inline", dataset: { ack: a.fingerprint }, onsubmit: async ev => {
      ev.preventDefault();
      try {
        await api(`api/v1/alerts/${a.fingerprint}/ack`, { method: "POST", body: { by: who.value, comment: comment.value } });
        status(`acknowledged ${a.rule} on ${aidOf(a.labels)}`);
        await refresh();
      } catch (e) { status("acknowledge failed: " + e, true); }
    } }, who, comment, el("button", { type: "submit" }, "ack"));
  }

  function silenceLike(a) {
    document.getElementById("sil-matchers").value =
      `alertname="${a.labels.alertname}", site="${a.labels.site}", actuator="${a.labels.actuator}"`;
    document.getElementById("sil-matchers").focus();
  }

  function activeRow(a) {
    const badge = el("span", { class: "badge " + (a.status === "firing" ? a.severity : "pending") }, a.severity);
    return el("tr", { dataset: { fingerprint: a.fingerprint } },
      el("td", {}, badge), el("td", {}, a.rule), el("td", {}, el("a", { href: link(aidOf(a.labels)) }, aidOf(a.labels))),
      el("td", {}, a.status + (a.suppressed ? " (muted)" : "")), el("td", {}, when(a.starts_at_ns)),
      el("td", {}, a.annotations.summary || ""),
      el("td", { class: "acked" }, a.acked_by ? `${a.acked_by}${a.ack_comment ? ": " + a.ack_comment : ""}` : ""),
      el("td", { class: "actions" }, ackForm(a), el("button", { type: "button", onclick: () => silenceLike(a) }, "silence…")));
  }

  function silenceRow(s) {
    const active = !s.expired && s.ends_at_ns > Date.now() * 1e6;
    const matchers = s.matchers.map(m => `${m.name}${m.isEqual === false ? "!" : ""}${m.isRegex ? "=~" : "="}"${m.value}"`);
    return el("tr", { dataset: { silence: s.id } },
      el("td", {}, matchers.join(", ")), el("td", {}, when(s.starts_at_ns)), el("td", {}, when(s.ends_at_ns)),
      el("td", {}, s.created_by), el("td", {}, s.comment), el("td", {}, active ? "active" : "expired"),
      el("td", {}, active ? el("button", { type: "button", onclick: async () => {
        try { await api(`api/v1/silences/${s.id}`, { method: "DELETE" }); await refresh(); }
        catch (e) { status("expire failed: " + e, true); }
      } }, "expire") : ""));
  }

  function historyRow(h) {
    const change = h.from_status || h.to_status ? `${h.from_status || ""} → ${h.to_status || ""}` : "";
    const detail = h.kind === "ack" ? `${h.detail.who}: ${h.detail.comment || ""}`
      : h.kind === "silence" ? `${h.detail.action} ${(h.detail.matchers || []).join(", ")} ${h.detail.by || ""}`
      : h.detail.reason || (h.detail.value !== undefined && h.detail.value !== null ? `value ${Number(h.detail.value).toPrecision(4)}` : "");
    return el("tr", {}, el("td", {}, when(h.wall_ns)), el("td", {}, h.kind), el("td", {}, names[h.fingerprint] || h.fingerprint),
      el("td", {}, change), el("td", {}, when(h.t_ns)), el("td", {}, detail));
  }

  async function refresh() {
    const [all, active, silences, history] = await Promise.all([api("api/v1/alerts?state=all"),
      api("api/v1/alerts?state=active"), api("api/v1/silences"), api("api/v1/alerts/history?limit=200")]);
    for (const a of all) names[a.fingerprint] = `${a.rule} ${aidOf(a.labels)}`;
    document.querySelector("#active tbody").replaceChildren(...(active.length ? active.map(activeRow)
      : [el("tr", {}, el("td", { colspan: 8, class: "muted" }, "no active alerts"))]));
    document.querySelector("#silences tbody").replaceChildren(...silences.slice().reverse().map(silenceRow));
    document.querySelector("#history tbody").replaceChildren(...history.map(historyRow));
    status(`${active.length} active alerts, ${silences.filter(s => !s.expired).length} silences`);
  }

  function parseMatchers(text) {
    // name="value", name!="value", name=~"re", name!~"re", separated by commas outside quotes
    return text.match(/[A-Za-z_][A-Za-z0-9_]*\s*(=~|!~|!=|=)\s*"(?:[^"\\]|\\.)*"/g) || [];
  }

  document.getElementById("silence-form").addEventListener("submit", async ev => {
    ev.preventDefault();
    const matchers = parseMatchers(document.getElementById("sil-matchers").value);
    if (!matchers.length) { status('no matcher: write them as name="value"', true); return; }
    try {
      await api("api/v1/silences", { method: "POST", body: { matchers,
        duration_s: Number(document.getElementById("sil-hours").value) * 3600,
        created_by: document.getElementById("sil-by").value, comment: document.getElementById("sil-comment").value } });
      status("silence created");
      await refresh();
    } catch (e) { status("silence failed: " + e, true); }
  });

  function showToken() { document.getElementById("token-state").textContent = PW.token() ? "token set" : "no token: read only"; }
  document.getElementById("token-form").addEventListener("submit", ev => {
    ev.preventDefault();
    PW.setToken(document.getElementById("token").value.trim());
    document.getElementById("token").value = "";
    showToken();
  });

  PW.nav("alerts");
  showToken();
  refresh().then(() => stream({ types: "alert" }, { alert: () => refresh().catch(e => status(String(e), true)) }))
    .catch(e => status("monitor unreachable: " + e, true));
})();
