// The dashboard in a real browser (headless Chromium driven by playwright-core), against a
// live server: node tests/browser/dashboard.mjs URL RUN_CSV
// Env: MICROSWIM_API_KEY (when the server requires keys), SCREENSHOT_DIR (default
// target/browser). Exits non-zero with a message on the first failed check.
import { chromium } from "playwright-core";
import fs from "node:fs";

const [URL, RUN] = process.argv.slice(2);
const KEY = process.env.MICROSWIM_API_KEY || "";
const OUT = process.env.SCREENSHOT_DIR || "target/browser";
fs.mkdirSync(OUT, { recursive: true });
const fail = (msg) => { console.error("[browser] FAIL: " + msg); process.exit(1); };
const check = (ok, msg) => { if (!ok) fail(msg); console.log("[browser] ok: " + msg); };
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function api(method, path, body) {
  const headers = KEY ? { authorization: "Bearer " + KEY } : {};
  if (body !== undefined) headers["content-type"] = "application/json";
  const res = await fetch(URL + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await res.text();
  if (!res.ok) fail(`${method} ${path}: ${res.status} ${text}`);
  return text ? JSON.parse(text) : null;
}

// The run: `# {header}` then a CSV with t, x, y, ... F, tau.
const lines = fs.readFileSync(RUN, "utf8").split("\n").filter((l) => l && !l.startsWith("#"));
const cols = lines[0].split(",");
const col = (row, name) => { const i = cols.indexOf(name); const v = row[i]; return i < 0 || v === "" ? undefined : Number(v); };
const rows = lines.slice(1).map((l) => l.split(","));
const frame = (r) => {
  const f = { t: col(r, "t") };
  for (const k of ["x", "y"]) if (col(r, k) !== undefined) f[k] = col(r, k);
  if (col(r, "F") !== undefined) f.applied = { force: col(r, "F"), torque: col(r, "tau") };
  return f;
};
const first = frame(rows[0]);
const created = await api("POST", "/v1/sessions", { initial: { x: first.x, y: first.y } });
const id = created.id;

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
const page = await browser.newPage({ viewport: { width: 1500, height: 1100 } });
page.on("pageerror", (e) => fail("page error: " + e.message));
const t0 = Date.now();
await page.goto(URL + "/?session=" + id);
// The paint entry is recorded once the frame is presented, possibly after `goto` returns:
// wait for it (buffered), at most 5 s.
const paint = await page.evaluate(() => new Promise((resolve) => {
  const fcp = (list) => list.getEntriesByName("first-contentful-paint")[0] || list.getEntriesByType("paint")[0];
  const now = fcp(performance);
  if (now) return resolve(now.startTime);
  new PerformanceObserver((l) => { const e = fcp(l); if (e) resolve(e.startTime); }).observe({ type: "paint", buffered: true });
  setTimeout(() => resolve(null), 5000);
}));
console.log(`[browser] first paint ${paint === null ? "?" : paint.toFixed(0)} ms after navigation (load took ${Date.now() - t0} ms)`);
if (KEY) {
  await page.waitForSelector("#key", { state: "visible", timeout: 5000 });
  check(true, "the dashboard asks for an API key");
  await page.fill("#key", KEY);
  await page.click("#usekey");
  await page.click(`tr[data-id="${id}"]`, { timeout: 5000 });
}
await page.waitForSelector(`tr[data-id="${id}"]`, { timeout: 5000 });
check(true, "the session is listed");
await sleep(300);
const canvases = ["traj", "phi", "health"];
const before = await page.evaluate((ids) => ids.map((c) => document.getElementById(c).toDataURL()), canvases);

// Stream 5 s of the run at 30 Hz while the page watches; the renderer's busy time over it.
const cdp = await page.context().newCDPSession(page);
await cdp.send("Performance.enable");
const busy = async () => (await cdp.send("Performance.getMetrics")).metrics.find((m) => m.name === "TaskDuration").value;
const b0 = await busy(), w0 = Date.now();
const N = 150;
for (let k = 0; k < N; k++) {
  const started = Date.now();
  await api("POST", `/v1/sessions/${id}/measurements`, frame(rows[k]));
  await sleep(Math.max(0, 1000 / 30 - (Date.now() - started)));
}
const cpu = (await busy() - b0) / ((Date.now() - w0) / 1000);
console.log(`[browser] a live session at 30 Hz cost the page ${(100 * cpu).toFixed(1)} % of one core (renderer task time / wall time)`);
await page.waitForFunction((n) => document.getElementById("v-frame").textContent === String(n), N, { timeout: 10000 });
check(true, `the live view reached frame ${N}`);
const after = await page.evaluate((ids) => ids.map((c) => document.getElementById(c).toDataURL()), canvases);
canvases.forEach((c, i) => check(before[i] !== after[i], `the ${c} plot changed`));

// The shown values are the REST estimate's, within display precision.
const s = await api("GET", `/v1/sessions/${id}`);
const e = s.latest.estimate;
const shown = await page.evaluate(() => ({
  xy: document.getElementById("v-xy").textContent, phi: document.getElementById("v-phi").textContent,
}));
const [sx, sy] = shown.xy.split(",").map(Number);
check(Math.abs(sx - e.x * 1e3) <= 1e-4 * Math.abs(e.x * 1e3) + 1e-9 && Math.abs(sy - e.y * 1e3) <= 1e-4 * Math.abs(e.y * 1e3) + 1e-9,
  `position shown ${shown.xy} mm = REST ${(e.x * 1e3).toPrecision(5)}, ${(e.y * 1e3).toPrecision(5)}`);
const sphi = Number(shown.phi.split("±")[0]);
check(Math.abs(sphi - e.phi) <= 1e-3 * Math.max(1, Math.abs(e.phi)), `heading shown ${shown.phi} = REST ${e.phi.toPrecision(4)}`);
await page.screenshot({ path: `${OUT}/live.png` });

// A controlled session: its reference is drawn (the reply's command.tracking.reference,
// the points the page keeps) and each frame's health is in the timeline.
const ctl = await api("POST", "/v1/sessions", { initial: { x: first.x, y: first.y }, controller: { reference: { kind: "figure8" } } });
await page.goto(URL + "/?session=" + ctl.id); // the key, if any, stays in sessionStorage
await page.waitForSelector(`tr[data-id="${ctl.id}"]`, { timeout: 5000 });
await sleep(300);
let last = null;
for (let k = 0; k < 30; k++) last = await api("POST", `/v1/sessions/${ctl.id}/measurements`, frame(rows[k]));
await page.waitForFunction(() => document.getElementById("v-frame").textContent === "30", null, { timeout: 10000 });
const kept = await page.evaluate(() => ({ rx: history.rx[history.rx.length - 1], ry: history.ry[history.ry.length - 1], health: history.health.slice(-1)[0] }));
const ref = last.command.tracking.reference;
check(Math.abs(kept.rx - ref[0] * 1e3) < 1e-9 && Math.abs(kept.ry - ref[1] * 1e3) < 1e-9,
  `the reference drawn is the reply's: (${kept.rx.toPrecision(5)}, ${kept.ry.toPrecision(5)}) mm`);
check(kept.health === last.diagnostics.health, `the health timeline's last frame is the reply's (${kept.health})`);
await page.screenshot({ path: `${OUT}/controlled.png` });
await page.goto(URL + "/?session=" + id);
await page.waitForSelector(`tr[data-id="${id}"]`, { timeout: 5000 });

// A job's progress shows and moves.
const job = await api("POST", "/v1/jobs/replay", { recording: id, estimator: { kind: "sdc" }, series: true });
await page.waitForFunction((jid) => [...document.querySelectorAll("#jobs tbody tr")].some((tr) =>
  tr.textContent.startsWith(jid.slice(0, 8)) && tr.textContent.includes("succeeded")), job.id, { timeout: 15000 });
check(true, "a replay job shows up and reaches succeeded");
await page.screenshot({ path: `${OUT}/jobs.png` });

// Its comparison: the summary states the job's own figure, and both plots are drawn.
const blank = await page.evaluate(() => ["cmp-traj", "cmp-diff"].map((c) => document.getElementById(c).toDataURL()));
await page.click(`button[data-job="${job.id}"]`, { timeout: 5000 });
await page.waitForFunction(() => document.getElementById("cmp-summary").textContent.includes("frames replayed"), null, { timeout: 5000 });
const report = (await api("GET", `/v1/jobs/${job.id}`)).result;
const summaryText = await page.textContent("#cmp-summary");
check(summaryText.startsWith(`${report.replayed} frames replayed`) && report.series.length === report.replayed,
  `the comparison shows the job's report: "${summaryText}"`);
const drawn = await page.evaluate(() => ["cmp-traj", "cmp-diff"].map((c) => document.getElementById(c).toDataURL()));
["cmp-traj", "cmp-diff"].forEach((c, i) => check(blank[i] !== drawn[i], `the ${c} plot is drawn`));
await page.locator("#compare").screenshot({ path: `${OUT}/compare.png` });

// A ρ fit: its progress moves in the jobs table, and its cancel button cancels it (POST
// /v1/jobs/{id}/cancel): the job stays, cancelled, with the best point so far.
const fit = await api("POST", "/v1/jobs/rho-optimization", {
  name: "browser", ultrasound_csv: fs.readFileSync(RUN, "utf8"),
  camera_csv: fs.readFileSync(RUN.replace(".ultrasound.", ".camera."), "utf8"),
  // A budget it does not reach before the cancel: no tolerance stop, many restarts.
  spec: { optimizer: { max_evaluations: 1000000, max_wall_time: 600, tolerance: 1e-300, grid_restarts: 50 } },
});
// Cell n of the fit's row in the jobs table (null: not listed).
const fitCell = (n) => page.evaluate(([jid, n]) => {
  const tr = [...document.querySelectorAll("#jobs tbody tr")].find((r) => r.cells[0].textContent === jid.slice(0, 8));
  return tr ? tr.cells[n].textContent : null;
}, [fit.id, n]);
const until = async (what, ok, ms) => {
  for (const t0 = Date.now(); !ok(await fitCell(what)); await sleep(100)) if (Date.now() - t0 > ms) fail("timed out: " + ok);
};
const evaluations = async () => Number(((await fitCell(3)) || "").match(/^(\d+) evals/)?.[1] ?? -1);
await until(3, (c) => /^\d+ evals/.test(c || ""), 15000);
const blankFit = await page.evaluate(() => document.getElementById("fit-conv").toDataURL());
const e1 = await evaluations();
await sleep(2500); // the tables refresh every 2 s
const e2 = await evaluations();
check(e2 > e1, `the ρ fit's progress moves (${e1} → ${e2} evaluations)`);
const progressText = await fitCell(3);
check(/best \d/.test(progressText), `its best cost is shown: "${progressText}"`);
await page.click(`#jobs tbody tr:has(td:text-is("${fit.id.slice(0, 8)}")) button:text-is("cancel")`, { timeout: 5000 });
await until(2, (c) => c === "cancelled", 10000);
const cancelled = await api("GET", `/v1/jobs/${fit.id}`);
check(cancelled.state === "cancelled" && cancelled.result !== null, "its cancel button cancels it; the job stays, with a result");
const conv = cancelled.convergence;
check(conv.length > 0 && conv.every((p, i) => i === 0 || (p.evaluations > conv[i - 1].evaluations && p.best_cost < conv[i - 1].best_cost)),
  `its convergence: ${conv.length} improvements, evaluations up and cost down`);
await page.waitForFunction((n) => document.getElementById("fit-id").textContent.includes(`cancelled, ${n} improvements`),
  conv.length, { timeout: 5000 });
const fitLabel = await page.textContent("#fit-id");
const shownRho = fitLabel.match(/ρ = ([^,]+(?:, [^,J]+){4}), J = ([^)]+)\)/);
check(shownRho && shownRho[1].split(", ").every((w, i) => Math.abs(Number(w) - cancelled.rho[i]) <= 5e-3 * Math.max(1e-3, Math.abs(cancelled.rho[i])) + 1e-12)
  && Math.abs(Number(shownRho[2]) - cancelled.result.fit.score.cost) <= 1e-3 * cancelled.result.fit.score.cost,
  `its result is shown: "${fitLabel}"`);
const drawnFit = await page.evaluate(() => document.getElementById("fit-conv").toDataURL());
check(drawnFit !== blankFit, "the convergence plot (best J against evaluations) is drawn");
await page.locator("section:has(#fit-conv)").screenshot({ path: `${OUT}/fit.png` });

// An unknown session shows an error.
await page.goto(URL + "/?session=00000000-0000-4000-8000-000000000000");
await page.waitForFunction(() => document.getElementById("live-error").textContent.length > 0, null, { timeout: 5000 });
check(true, "an unknown session id shows an error: " + await page.textContent("#live-error"));
await page.screenshot({ path: `${OUT}/unknown.png` });
await browser.close();
console.log(`[browser] screenshots in ${OUT}`);
