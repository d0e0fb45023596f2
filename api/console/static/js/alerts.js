// Alerts (what the service raises on the telemetry socket: watchdog, fence, link trust, restore) as
// toasts and in a log; the audit view for commanders; the confirmation dialog of every command.

import { api } from "./api.js";

const TOAST_MS = 8000;
const MAX_LOG = 500;

export function toast(text, kind = "alert") {
  const node = document.createElement("div");
  node.className = `toast ${kind === "alert" ? "" : kind}`;
  node.textContent = text;
  document.getElementById("toasts").append(node);
  setTimeout(() => node.remove(), TOAST_MS);
}

export class AlertLog {
  constructor() {
    this.count = 0;
    this.list = document.getElementById("alert-log");
  }

  add(alerts) {
    for (const a of alerts) {
      this.count += 1;
      const where = [a.mission_id ? `mission ${a.mission_id}` : null, a.vehicle ? `vehicle ${a.vehicle}` : null]
        .filter(Boolean).join(", ");
      const text = `${a.kind}${where ? ` (${where})` : ""}: ${a.message}`;
      toast(text);
      const item = document.createElement("li");
      item.dataset.kind = a.kind;
      item.textContent = `${a.time.slice(11, 19)} ${text}`;
      this.list.prepend(item);
      if (this.list.children.length > MAX_LOG) this.list.lastElementChild.remove();
    }
    document.getElementById("alert-count").textContent = this.count ? `(${this.count})` : "";
  }
}

export async function refreshAudit() {
  const rows = document.getElementById("audit-rows");
  try {
    const entries = await api("/audit?limit=200");
    rows.replaceChildren(...entries.map((e) => {
      const tr = document.createElement("tr");
      for (const value of [String(e.at ?? e.time ?? "").slice(0, 19).replace("T", " "), e.officer, e.action,
        e.target, e.outcome]) {
        const td = document.createElement("td");
        td.textContent = value ?? "";
        tr.append(td);
      }
      return tr;
    }));
  } catch (err) {
    const tr = document.createElement("tr");
    tr.textContent = `audit: ${err.message}`;
    rows.replaceChildren(tr);
  }
}

// A modal yes/no; resolves true only on Confirm.
export function confirmDialog(text) {
  const modal = document.getElementById("confirm");
  document.getElementById("confirm-text").textContent = text;
  modal.hidden = false;
  return new Promise((resolve) => {
    const done = (answer) => {
      modal.hidden = true;
      yes.removeEventListener("click", onYes);
      no.removeEventListener("click", onNo);
      resolve(answer);
    };
    const yes = document.getElementById("confirm-yes");
    const no = document.getElementById("confirm-no");
    const onYes = () => done(true);
    const onNo = () => done(false);
    yes.addEventListener("click", onYes);
    no.addEventListener("click", onNo);
  });
}
