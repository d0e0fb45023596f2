// The console's entry: log in with a token, then the map, the live fleet, missions and alerts.

import { api, setToken, telemetryUrl, token } from "./api.js";
import { AlertLog, confirmDialog, refreshAudit, toast } from "./alerts.js";
import { Fleet, stats, TELEMETRY_RATE_HZ } from "./fleet.js";
import { createMap, DrawTool, loadBase } from "./map.js";
import { Missions } from "./missions.js";

window.uavcConsole = { stats, ready: false };

function showTab(name) {
  document.querySelectorAll(".tabs button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll(".tab").forEach((t) => { t.hidden = t.id !== `tab-${name}`; });
  if (name === "audit") refreshAudit();
}

function logout(message) {
  setToken(null);
  sessionStorage.setItem("uavc.logout", message || "");
  location.reload();
}

// The telemetry socket opens beside the whoami request instead of after it (one round trip less
// to the first fleet frame); what it receives meanwhile is kept for the fleet.
function openEarlySocket() {
  const early = { socket: new WebSocket(telemetryUrl(TELEMETRY_RATE_HZ)), received: [] };
  early.socket.onmessage = (event) => {
    early.received = [{ data: event.data, receivedAt: performance.now() }]; // only the newest frame matters
  };
  return early;
}

async function start() {
  let who;
  const early = openEarlySocket();
  try {
    who = await api("/console/whoami");
  } catch (err) {
    early.socket.close();
    setToken(null);
    showLogin(err.status === 401 ? `the token was refused: ${err.message}` : err.message);
    return;
  }
  document.getElementById("login").hidden = true;
  document.getElementById("app").hidden = false;
  document.body.dataset.role = who.role;
  document.getElementById("officer").textContent = `${who.name} (${who.role})`;
  // observers see everything and command nothing: the API refuses them anyway, the page hides the controls
  document.querySelectorAll(".commander-only").forEach((node) => { node.hidden = !who.may_command; });
  document.querySelectorAll(".tabs button").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab)));
  document.getElementById("audit-refresh").addEventListener("click", refreshAudit);
  document.getElementById("logout").addEventListener("click", () => logout("logged out"));

  const view = createMap(document.getElementById("map"));
  // the base is drawn when it comes; the fleet does not wait for it
  loadBase(view).catch((err) => toast(`map base: ${err.message}`));
  let missions = null;
  const draw = new DrawTool(view, (d) => missions && missions.drawChanged(d));
  missions = new Missions(view, draw, { mayCommand: who.may_command, confirm: confirmDialog, showTab });
  const alerts = new AlertLog();
  const linkState = document.getElementById("link-state");
  const fleet = new Fleet(view, {
    mayCommand: who.may_command,
    confirm: confirmDialog,
    toast,
    onMissions: (list) => missions.live(list),
    onAlerts: (list) => alerts.add(list),
    onLink: (live, text, fatal) => {
      linkState.textContent = text;
      linkState.classList.toggle("live", live);
      if (fatal) logout(text);
    },
  });
  fleet.connect(early);
  missions.startPolling();
  window.uavcConsole = { stats, ready: true, view, fleet, missions, draw, who };
}

function showLogin(message) {
  document.getElementById("app").hidden = true;
  document.getElementById("login").hidden = false;
  document.getElementById("login-error").textContent = message || "";
}

document.getElementById("login-form").addEventListener("submit", (e) => {
  e.preventDefault();
  setToken(document.getElementById("login-token").value.trim());
  start();
});

if (token()) {
  start();
} else {
  showLogin(sessionStorage.getItem("uavc.logout") || "");
  sessionStorage.removeItem("uavc.logout");
}
