// taskkb's web page: plain JavaScript over the JSON API of `taskkb serve` (docs/server.md).
// No build step and no library: the DOM is built with createElement (never innerHTML, so
// that no stored text can inject markup), and a task's tree is laid out here as SVG.
"use strict";

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- DOM helpers

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  setAttrs(node, attrs);
  for (const c of children.flat(Infinity)) {
    if (c !== null && c !== undefined && c !== false) {
      node.append(c instanceof Node ? c : String(c));
    }
  }
  return node;
}

const SVG_NS = "http://www.w3.org/2000/svg";

function svg(tag, attrs, ...children) {
  const node = document.createElementNS(SVG_NS, tag);
  setAttrs(node, attrs);
  for (const c of children.flat(Infinity)) {
    if (c !== null && c !== undefined && c !== false) {
      node.append(c instanceof Node ? c : String(c));
    }
  }
  return node;
}

function setAttrs(node, attrs) {
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
}

function show(container, ...children) {
  container.replaceChildren(...children.flat(Infinity));
}

function fmt(x, digits = 3) {
  return typeof x === "number" && Number.isFinite(x) ? x.toFixed(digits) : "–";
}

function status(text) {
  $("status").textContent = text;
}

// ---------------------------------------------------------------- the API

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

/** Calls the API; a non-2xx answer becomes an ApiError with the server's one line. */
async function api(path, { method = "GET", json, form, token } = {}) {
  const headers = { Accept: "application/json" };
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form) {
    body = form;
  }
  if (token) headers.Authorization = "Bearer " + token;
  let res;
  try {
    res = await fetch(path, { method, headers, body });
  } catch (exc) {
    throw new ApiError(0, "the server cannot be reached (" + exc.message + ")");
  }
  const type = res.headers.get("content-type") || "";
  const data = type.includes("json") ? await res.json().catch(() => null) : await res.text();
  if (!res.ok) {
    let msg = res.statusText || "request failed";
    if (data && typeof data === "object" && data.error) msg = data.error;
    else if (data && typeof data === "object" && data.detail) msg = JSON.stringify(data.detail);
    else if (typeof data === "string" && data.trim()) msg = data.trim().slice(0, 300);
    throw new ApiError(res.status, msg);
  }
  return data;
}

function errorBox(exc) {
  const text = exc instanceof ApiError
    ? (exc.status ? `Error ${exc.status}: ${exc.message}` : `Error: ${exc.message}`)
    : `Error: ${exc && exc.message ? exc.message : exc}`;
  status(text);
  return el("p", { class: "error", role: "alert", "data-status": exc.status ?? "" }, text);
}

/** Runs fn, showing "busy" on the container and any error inside it. */
async function run(container, fn) {
  container.setAttribute("aria-busy", "true");
  try {
    await fn();
  } catch (exc) {
    show(container, errorBox(exc));
    if (!(exc instanceof ApiError)) console.error(exc);
  } finally {
    container.setAttribute("aria-busy", "false");
  }
}

async function refreshHealth() {
  try {
    const h = await api("/api/health");
    $("health").textContent = `${h.tasks} tasks · revision ${h.revision}`;
  } catch (exc) {
    $("health").textContent = "server: " + exc.message;
  }
}

// ---------------------------------------------------------------- search and results

let lastQuery = null; // {kind: "json"|"file", body|file, label}

function searchOptions() {
  const opts = { k: Number($("k").value) || 10, method: $("method").value };
  const category = $("category").value.trim();
  if (category) opts.category = category;
  if ($("explain").checked) opts.explain = true;
  return opts;
}

async function runQuery(query) {
  lastQuery = query;
  const box = $("results");
  status("Searching…");
  await run(box, async () => {
    const opts = searchOptions();
    let data;
    if (query.kind === "file") {
      const form = new FormData();
      form.append("file", query.file, query.file.name);
      for (const [k, v] of Object.entries(opts)) form.append(k, String(v));
      if (query.tree) form.append("tree", query.tree);
      data = await api("/api/similar/upload", { method: "POST", form });
    } else {
      data = await api("/api/similar", { method: "POST", json: { ...query.body, ...opts } });
    }
    const results = Array.isArray(data) ? data : data.results || [];
    show(box, resultsTable(results, `${results.length} answers for ${query.label}`,
      Boolean(opts.explain)));
    status(`${results.length} answers for ${query.label}.`);
  });
}

function taskLink(id, text) {
  return el("a", { href: `#task/${id}`, "data-task": id }, text ?? String(id));
}

function resultsTable(results, caption, explain) {
  if (!results.length) return el("p", { class: "muted" }, "No answers.");
  const head = el("tr", null, ["Rank", "Id", "Tree", "Category", "Source", "Score"]
    .map((h) => el("th", { scope: "col" }, h)));
  const rows = [];
  results.forEach((r, i) => {
    const tree = r.tree_id ?? r.tree ?? "";
    rows.push(el("tr", { class: "result", "data-id": r.id },
      el("td", null, r.rank ?? i + 1),
      el("td", null, taskLink(r.id)),
      el("td", null, taskLink(r.id, tree)),
      el("td", null, r.category ?? ""),
      el("td", { class: "src" }, r.source ?? ""),
      el("td", { class: "num" }, fmt(r.score))));
    if (explain && r.explain) {
      rows.push(el("tr", { class: "why" }, el("td", { colspan: 6 }, explainView(r.explain))));
    }
  });
  return el("table", { class: "results" }, el("caption", null, caption),
    el("thead", null, head), el("tbody", null, rows));
}

function explainView(ex) {
  const parts = [];
  const signals = Object.entries(ex.signals || {});
  if (signals.length) {
    parts.push(el("p", null, el("strong", null, "Signals: "), signals.map(([name, s], i) =>
      [i ? "; " : "", `${name} ${fmt(s.score)}`,
        s.cosine !== undefined ? ` (cosine ${fmt(s.cosine)})` : "",
        s.rank !== undefined && s.rank !== null ? `, rank ${s.rank}` : ""])));
  }
  const terms = ex.shared_terms || [];
  if (terms.length) {
    parts.push(el("p", null, el("strong", null, "Shared terms: "),
      terms.map((t, i) => [i ? ", " : "", el("code", null, t.term), ` ${fmt(t.weight)}`])));
  }
  for (const [key, title] of [["shared_actions", "Shared actions: "],
    ["shared_subtrees", "Shared sub-trees: "]]) {
    const items = ex[key] || [];
    if (items.length) {
      parts.push(el("p", null, el("strong", null, title),
        items.map((a, i) => [i ? ", " : "", el("code", null, a)])));
    }
  }
  if (!parts.length) parts.push(el("p", { class: "muted" }, "Nothing shared."));
  return el("div", { class: "explain" }, parts);
}

// ---------------------------------------------------------------- tree diagram

const NODE_H = 30;
const LEVEL_GAP = 44;
const SIB_GAP = 12;
const CHAR_W = 7;

function kindGroup(kind) {
  switch (kind) {
    case "Sequence": case "Fallback": case "Parallel": case "Control": return "control";
    case "Decorator": return "decorator";
    case "Condition": return "condition";
    case "SubTree": return "subtree";
    default: return "action";
  }
}

const CONTROL_MARK = { Sequence: "→ ", Fallback: "? ", Parallel: "⇉ " };

function nodeLabel(n) {
  let text = (CONTROL_MARK[n.kind] || "") + n.id;
  if (n.name && n.name !== n.id) text += ` "${n.name}"`;
  return text.length > 30 ? text.slice(0, 29) + "…" : text;
}

function nodeTitle(n) {
  const lines = [`${n.kind}: ${n.id}`];
  if (n.name) lines.push(`name: ${n.name}`);
  for (const [k, v] of Object.entries(n.ports || {})) lines.push(`${k} = ${v}`);
  return lines.join("\n");
}

/**
 * A tidy layout (after Reingold and Tilford): each sub-tree is laid out on its own, then
 * siblings are pushed apart as little as their contours (the leftmost and rightmost extent
 * at each depth) allow, and a parent is centred over its first and last child. Returns the
 * nodes with absolute centres (x, y) and the drawing's size.
 */
function layoutTree(root) {
  function build(n, depth) {
    const text = nodeLabel(n);
    const w = Math.max(44, text.length * CHAR_W + 18);
    const kids = (n.children || []).map((c) => build(c, depth + 1));
    const item = { n, text, w, depth, kids, offsets: [] };
    if (!kids.length) {
      item.left = [-w / 2];
      item.right = [w / 2];
      return item;
    }
    let accL = [];
    let accR = [];
    const offs = [];
    for (const k of kids) {
      let off = 0;
      if (offs.length) {
        off = -Infinity;
        const common = Math.min(accR.length, k.left.length);
        for (let d = 0; d < common; d++) off = Math.max(off, accR[d] - k.left[d] + SIB_GAP);
      }
      offs.push(off);
      for (let d = 0; d < k.left.length; d++) {
        const l = k.left[d] + off;
        const r = k.right[d] + off;
        accL[d] = d < accL.length ? Math.min(accL[d], l) : l;
        accR[d] = d < accR.length ? Math.max(accR[d], r) : r;
      }
    }
    const mid = (offs[0] + offs[offs.length - 1]) / 2;
    item.offsets = offs.map((o) => o - mid);
    item.left = [-w / 2, ...accL.map((v) => v - mid)];
    item.right = [w / 2, ...accR.map((v) => v - mid)];
    return item;
  }
  const top = build(root, 0);
  const nodes = [];
  const edges = [];
  (function place(item, x, parent) {
    const y = item.depth * (NODE_H + LEVEL_GAP);
    const placed = { ...item, x, y };
    nodes.push(placed);
    if (parent) edges.push([parent, placed]);
    item.kids.forEach((k, i) => place(k, x + item.offsets[i], placed));
  })(top, 0, null);
  const minX = Math.min(...top.left);
  const maxX = Math.max(...top.right);
  const pad = 8;
  for (const p of nodes) {
    p.x += pad - minX;
    p.y += pad + NODE_H / 2;
  }
  const depth = top.left.length;
  return {
    nodes,
    edges,
    width: maxX - minX + 2 * pad,
    height: depth * NODE_H + (depth - 1) * LEVEL_GAP + 2 * pad,
  };
}

function nodeShape(group, w, h) {
  const x = -w / 2;
  const y = -h / 2;
  switch (group) {
    case "condition":
      return svg("ellipse", { class: "shape", rx: w / 2, ry: h / 2 });
    case "decorator": {
      const c = h / 2;
      const pts = [[x + c, y], [x + w - c, y], [x + w, 0], [x + w - c, -y], [x + c, -y], [x, 0]];
      return svg("polygon", { class: "shape", points: pts.map((p) => p.join(",")).join(" ") });
    }
    case "subtree":
      return [svg("rect", { class: "shape", x, y, width: w, height: h }),
        svg("rect", { class: "inner", x: x + 3, y: y + 3, width: w - 6, height: h - 6 })];
    case "control":
      return svg("rect", { class: "shape", x, y, width: w, height: h, rx: 2 });
    default:
      return svg("rect", { class: "shape", x, y, width: w, height: h, rx: 9 });
  }
}

/** A task's tree: `tree` ({format, id, root}) of GET /api/tasks/{id}, or a top-level `root`. */
function treeOf(task) {
  return task.tree && typeof task.tree === "object" ? task.tree : { root: task.root };
}

function treeDiagram(tree, caption) {
  const root = tree.root || tree;
  const lay = layoutTree(root);
  const edgePaths = lay.edges.map(([a, b]) => {
    const y1 = a.y + NODE_H / 2;
    const y2 = b.y - NODE_H / 2;
    const ym = (y1 + y2) / 2;
    return svg("path", { d: `M${a.x},${y1} C${a.x},${ym} ${b.x},${ym} ${b.x},${y2}` });
  });
  const nodeEls = lay.nodes.map((p) => {
    const group = kindGroup(p.n.kind);
    return svg("g", {
      class: `node k-${group}`, "data-kind": p.n.kind, "data-id": p.n.id,
      transform: `translate(${p.x},${p.y})`,
    }, svg("title", null, nodeTitle(p.n)), nodeShape(group, p.w, NODE_H),
    svg("text", { "text-anchor": "middle", dy: "0.35em" }, p.text));
  });
  const title = `${caption}: ${lay.nodes.length} nodes`;
  const drawing = svg("svg", {
    class: "tree", role: "img", "aria-label": title,
    width: Math.ceil(lay.width), height: Math.ceil(lay.height),
    viewBox: `0 0 ${Math.ceil(lay.width)} ${Math.ceil(lay.height)}`,
  }, svg("title", null, title), svg("g", { class: "edges" }, edgePaths),
  svg("g", { class: "nodes" }, nodeEls));
  return el("figure", { class: "diagram" },
    el("div", { class: "scroll", tabindex: 0, role: "group", "aria-label": title }, drawing),
    el("figcaption", null, `${lay.nodes.length} nodes. `, legend()));
}

function legend() {
  const items = [["control", "control"], ["decorator", "decorator"], ["action", "action"],
    ["condition", "condition"], ["subtree", "sub-tree"]];
  return el("span", { class: "legend" }, items.map(([g, name]) =>
    el("span", { class: "legend-item" },
      svg("svg", { width: 30, height: 16, viewBox: "-15 -8 30 16", "aria-hidden": "true" },
        svg("g", { class: `node k-${g}` }, nodeShape(g, 28, 14))), ` ${name}`)));
}

// ---------------------------------------------------------------- a task

async function fetchTask(id) {
  const [task, source] = await Promise.all([
    api(`/api/tasks/${encodeURIComponent(id)}`),
    api(`/api/tasks/${encodeURIComponent(id)}/source`).catch((exc) => `(${exc.message})`),
  ]);
  return { task, source: typeof source === "string" ? source : JSON.stringify(source) };
}

/** The tree ID of a task summary (`tree_id`, or `tree` when that is the ID). */
function taskTree(t) {
  return t.tree_id ?? (typeof t.tree === "string" ? t.tree : (t.tree && t.tree.id) ?? "");
}

function taskSummary(t) {
  const tags = Array.isArray(t.tags) ? t.tags.join(", ") : (t.tags || "");
  return el("dl", { class: "summary" },
    el("dt", null, "Tree"), el("dd", null, taskTree(t)),
    el("dt", null, "Category"), el("dd", null, t.category ?? ""),
    el("dt", null, "Tags"), el("dd", null, tags || "–"),
    el("dt", null, "Source"), el("dd", null, t.source ?? ""));
}

async function openTask(id, focus = true) {
  const box = $("task-view");
  $("task-id").value = id;
  status(`Loading task ${id}…`);
  await run(box, async () => {
    const { task, source } = await fetchTask(id);
    const heading = el("h3", { tabindex: -1, id: "task-title" },
      `Task ${task.id}: ${taskTree(task)}`);
    show(box,
      heading,
      taskSummary(task),
      el("div", { class: "row" },
        el("button", { type: "button", onclick: () => similarTo(task) }, "Find similar tasks"),
        el("button", { type: "button", onclick: () => compareWith(task.id) },
          "Compare with another task")),
      treeDiagram(treeOf(task), `Tree of task ${task.id}`),
      el("details", { open: true }, el("summary", null, "Source"),
        el("pre", { class: "source" }, el("code", null, source))));
    status(`Task ${task.id} shown.`);
    if (focus) heading.focus();
  });
}

function similarTo(task) {
  $("search").scrollIntoView();
  runQuery({ kind: "json", body: { id: task.id }, label: `task ${task.id}` });
}

function compareWith(id) {
  $("cmp-a").value = id;
  $("cmp-b").focus();
}

// ---------------------------------------------------------------- compare

async function compare(a, b, method) {
  const box = $("compare-view");
  status("Comparing…");
  await run(box, async () => {
    const [res, ta, tb] = await Promise.all([
      api("/api/compare", { method: "POST", json: { ids: [a, b], method } }),
      fetchTask(a), fetchTask(b),
    ]);
    const m = res.matrix || res.angular;
    const sim = m[0][1];
    const column = ({ task, source }) => el("div", { class: "side" },
      el("h3", null, taskLink(task.id, `Task ${task.id}: ${taskTree(task)}`)),
      taskSummary(task), treeDiagram(treeOf(task), `Tree of task ${task.id}`),
      el("details", null, el("summary", null, "Source"),
        el("pre", { class: "source" }, el("code", null, source))));
    show(box,
      el("p", { class: "similarity" }, `Similarity (angular, ${method}): `,
        el("strong", { id: "cmp-sim" }, fmt(sim))),
      el("div", { class: "sides" }, column(ta), column(tb)));
    status(`Similarity of ${a} and ${b}: ${fmt(sim)}.`);
  });
}

// ---------------------------------------------------------------- transfer

async function transfer(body) {
  const box = $("transfer-view");
  status("Transferring…");
  await run(box, async () => {
    const r = await api("/api/transfer", { method: "POST", json: body });
    const facts = [
      ["Path", r.path], ["Factor", fmt(r.factor)], ["Derived factor", fmt(r.derived_factor)],
      ["Exact", r.exact === undefined ? "–" : (r.exact ? "yes" : "no")],
      ["Sim(h, source)", fmt(r.sim_to_source)], ["Sim(h, replaced tree)", fmt(r.sim_to_replaced)],
      ["Cosine to the replaced tree", fmt(r.cosine_to_replaced)],
    ];
    const answers = r.answers || [];
    show(box,
      el("dl", { class: "summary" }, facts.map(([k, v]) => [el("dt", null, k),
        el("dd", null, v ?? "–")])),
      r.note ? el("p", { class: "note" }, r.note) : null,
      resultsTable(answers, `${answers.length} answers nearest the transferred tree`, false));
    status(`${answers.length} answers for the transfer.`);
  });
}

// ---------------------------------------------------------------- map

const PALETTE = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948",
  "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac"];

async function drawMap(method) {
  const box = $("map-view");
  status("Drawing the map…");
  await run(box, async () => {
    const data = await api(`/api/map?method=${encodeURIComponent(method)}`);
    const pts = data.points || [];
    if (!pts.length) {
      show(box, el("p", { class: "muted" }, "No stored vectors for this method."));
      return;
    }
    const cats = [...new Set(pts.map((p) => p.category ?? ""))].sort();
    const colour = (c) => PALETTE[cats.indexOf(c ?? "") % PALETTE.length];
    const W = 640;
    const H = 420;
    const M = 16;
    const xs = pts.map((p) => p.x);
    const ys = pts.map((p) => p.y);
    const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
    const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
    // One scale for both axes (PCA distances stay true), the cloud centred.
    const scale = Math.min((W - 2 * M) / ((x1 - x0) || 1), (H - 2 * M) / ((y1 - y0) || 1));
    const cx = (W - (x1 - x0) * scale) / 2;
    const cy = (H - (y1 - y0) * scale) / 2;
    const sx = (x) => cx + (x - x0) * scale;
    const sy = (y) => H - cy - (y - y0) * scale;
    const focusable = pts.length <= 300; // past that, Tab would cross every point
    const dots = pts.map((p) => svg("a", {
      href: `#task/${p.id}`, class: "pt", "data-task": p.id,
      tabindex: focusable ? null : -1,
      "aria-label": `task ${p.id}: ${p.tree_id ?? ""} (${p.category ?? "no category"})`,
    }, svg("circle", { cx: sx(p.x).toFixed(1), cy: sy(p.y).toFixed(1), r: 4.5,
      fill: colour(p.category) }),
    svg("title", null, `${p.id}: ${p.tree_id ?? ""} (${p.category ?? "no category"})`)));
    const title = `PCA map of ${pts.length} tasks (${method})`;
    show(box,
      el("figure", { class: "diagram" },
        svg("svg", { class: "map", role: "group", "aria-label": title, width: W, height: H,
          viewBox: `0 0 ${W} ${H}` }, svg("title", null, title),
        svg("rect", { class: "frame", x: 0.5, y: 0.5, width: W - 1, height: H - 1 }), dots),
        el("figcaption", null, `${title}. Select a point to open its task. `,
          el("span", { class: "legend" }, cats.map((c) => el("span", { class: "legend-item" },
            el("span", { class: "dot", style: `background:${colour(c)}` }),
            ` ${c || "no category"}`))))));
    status(`Map of ${pts.length} tasks drawn.`);
  });
}

// ---------------------------------------------------------------- ingest (a write)

async function ingest() {
  const box = $("ingest-view");
  const files = $("ing-files").files;
  if (!files.length) {
    show(box, el("p", { class: "error", role: "alert" }, "Choose at least one file."));
    return;
  }
  const form = new FormData();
  for (const f of files) form.append("files", f, f.name);
  const category = $("ing-category").value.trim();
  const tags = $("ing-tags").value.trim();
  if (category) form.append("category", category);
  if (tags) form.append("tags", tags);
  status("Ingesting…");
  await run(box, async () => {
    const r = await api("/api/ingest", { method: "POST", form, token: $("token").value.trim() });
    const refused = r.refused || [];
    show(box,
      el("p", { class: "ok" }, `Added ${r.added ?? 0}, updated ${r.updated ?? 0}, ` +
        `unchanged ${r.unchanged ?? 0}, refused ${refused.length}` +
        (r.revision !== undefined ? `; revision ${r.revision}.` : ".")),
      refused.length ? el("ul", null, refused.map((x) => el("li", null,
        `${x.file}: ${x.reason}`))) : null);
    status(`Ingested: ${r.added ?? 0} added.`);
    refreshHealth();
  });
}

// ---------------------------------------------------------------- wiring

function onSubmit(id, fn) {
  $(id).addEventListener("submit", (ev) => {
    ev.preventDefault();
    fn();
  });
}

function wire() {
  onSubmit("search-form", () => {
    const text = $("q").value.trim();
    if (text) runQuery({ kind: "json", body: { text }, label: `“${text}”` });
  });
  $("explain").addEventListener("change", () => { if (lastQuery) runQuery(lastQuery); });

  const fileInput = $("tree-file");
  const uploadFile = (file) => {
    if (!file) return;
    const tree = $("tree-id").value.trim();
    runQuery({ kind: "file", file, tree: tree || undefined, label: `file ${file.name}` });
  };
  fileInput.addEventListener("change", () => {
    uploadFile(fileInput.files[0]);
    fileInput.value = ""; // choosing the same file again searches again
  });
  const drop = $("drop");
  for (const ev of ["dragenter", "dragover"]) {
    drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); });
  }
  for (const ev of ["dragleave", "drop"]) {
    drop.addEventListener(ev, () => drop.classList.remove("over"));
  }
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    uploadFile(e.dataTransfer && e.dataTransfer.files[0]);
  });

  onSubmit("task-form", () => { location.hash = `#task/${$("task-id").value}`; });
  onSubmit("compare-form", () => compare(Number($("cmp-a").value), Number($("cmp-b").value),
    $("cmp-method").value));
  onSubmit("transfer-form", () => transfer({
    source: Number($("tr-source").value), where: $("tr-where").value.trim(),
    new: Number($("tr-new").value), k: Number($("tr-k").value) || 10,
    method: $("tr-method").value,
  }));
  onSubmit("map-form", () => drawMap($("map-method").value));
  onSubmit("ingest-form", ingest);

  // A link to the task already in the address bar fires no hashchange: open it anyway.
  document.addEventListener("click", (e) => {
    const a = e.target.closest && e.target.closest("a[data-task]");
    if (a && a.getAttribute("href") === location.hash) {
      e.preventDefault();
      route();
    }
  });
  window.addEventListener("hashchange", route);
  route();
  refreshHealth();
}

/** `#task/N` opens task N (result and map links use it, so Back returns). */
function route() {
  const m = /^#task\/(\d+)$/.exec(location.hash);
  if (m) {
    $("task").scrollIntoView();
    openTask(Number(m[1]));
  }
}

document.addEventListener("DOMContentLoaded", wire);
