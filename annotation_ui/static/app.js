// The batch page: one task at a time from the task API; answers go back as JSON.
// Everything shown is written with textContent / attributes, never as HTML.
(function () {
  "use strict";
  const body = document.body;
  const api = body.dataset.api;
  const doneUrl = body.dataset.done;
  const total = Number(body.dataset.total);
  let index = Number(body.dataset.start);
  let task = null;
  let choice; // undefined: not chosen; null: none acceptable; "A".."E"
  let quality = null;
  let step = "choice"; // which the keys 1-5/0 or g/a/u/2 answer: "2" is candidate B in step choice, 2D in step rating
  let busy = false;

  const $ = (id) => document.getElementById(id);
  const show = (msg) => { $("error").textContent = msg || ""; };

  function img(src, alt, cls) {
    const el = document.createElement("img");
    el.src = src; el.alt = alt; if (cls) el.className = cls;
    return el;
  }

  function render() {
    $("progress").textContent = "Task " + (index + 1) + " of " + total;
    $("progress-bar").value = task.answered;
    $("overlay").src = task.overlay;
    $("category").textContent = task.category || "object";
    const box = $("candidates");
    box.replaceChildren();
    task.candidates.forEach((c, k) => {
      const b = document.createElement("button");
      b.type = "button"; b.className = "choice letter-" + c.letter; b.dataset.choice = c.letter;
      const label = document.createElement("span");
      label.className = "label"; label.textContent = (k + 1) + " · " + c.letter;
      label.style.color = c.color; // the wireframe's colour in the overlay (set through the CSSOM: CSP-safe)
      b.append(label, img(c.crop, "candidate " + c.letter + " projected", "crop"));
      c.views.forEach((v, n) => b.append(img(v, "candidate " + c.letter + " view " + (n + 1), "view")));
      b.addEventListener("click", () => setChoice(c.letter));
      box.append(b);
    });
    choice = undefined; quality = null; step = "choice";
    if (task.answer) { choice = task.answer.choice; quality = task.answer.quality; step = "rating"; }
    update();
  }

  function update() {
    document.querySelectorAll(".choice").forEach((b) => {
      const v = b.dataset.choice === "" ? null : b.dataset.choice;
      b.classList.toggle("selected", choice !== undefined && v === choice);
    });
    document.querySelectorAll(".quality").forEach((b) => b.classList.toggle("selected", b.dataset.quality === quality));
    const ro = task && (task.read_only || task.answer);
    $("submit").disabled = busy || choice === undefined || quality === null || (task && task.read_only);
    $("step").textContent = ro && task.answer ? "Answered." :
      step === "choice" ? "Choose a candidate (1-5) or none (0)." : "Rate it (g, a, u, 2); Enter submits; Backspace goes back to the choice.";
  }

  function setChoice(v) { choice = v; step = "rating"; show(""); update(); }
  function setQuality(q) { quality = q; show(""); update(); }

  async function load(i) {
    index = i;
    const r = await fetch(api + "/tasks/" + i, { credentials: "same-origin" });
    if (!r.ok) { show("Could not load the task (" + r.status + ")."); return; }
    task = await r.json();
    render();
  }

  async function submit() {
    if (busy || choice === undefined || quality === null || task.read_only) return;
    busy = true; update();
    try {
      const r = await fetch(api + "/tasks/" + index, {
        method: "POST", credentials: "same-origin",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ choice: choice, quality: quality }),
      });
      const data = await r.json().catch(() => ({}));
      if (!r.ok) { show(data.detail || ("Not saved (" + r.status + ")")); return; }
      if (data.done) { window.location.assign(doneUrl); return; }
      if (index + 1 < total) { await load(index + 1); } else { window.location.assign(doneUrl); }
    } catch (e) {
      show("Not saved: the connection failed. Press Enter to try again.");
    } finally {
      busy = false; if (task) update();
    }
  }

  document.querySelectorAll(".quality").forEach((b) => b.addEventListener("click", () => setQuality(b.dataset.quality)));
  $("choice-none").addEventListener("click", () => setChoice(null));
  $("submit").addEventListener("click", submit);

  document.addEventListener("keydown", (ev) => {
    if (!task || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const k = ev.key;
    if (k === "Enter") { ev.preventDefault(); submit(); return; }
    if (k === "Backspace") { ev.preventDefault(); step = "choice"; update(); return; }
    if (step === "choice") {
      if (k === "0") { setChoice(null); return; }
      const n = Number(k);
      if (n >= 1 && n <= task.letters.length) { setChoice(task.letters[n - 1]); return; }
    }
    const q = { g: "good_fit", a: "acceptable", u: "unacceptable_3d", 2: "unacceptable_2d" }[k.toLowerCase()];
    if (q && (step === "rating" || k !== "2")) setQuality(q);
  });

  if (index >= total) { window.location.assign(doneUrl); } else { load(index); }
})();
