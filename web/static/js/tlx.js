// NASA-TLX in the questionnaire (server/study/instruments.py): six scales of 21 marks, 0 to 100
// in steps of 5, as on the paper form, each a radio group (keyboard: arrows move the mark).
// Nothing is marked at first: an unmarked scale is an unanswered one, never a default.
window.PsnTlx = (function () {
  "use strict";

  function build(item) {
    const box = document.createElement("fieldset");
    box.className = "tlx";
    box.id = `q-${item.id}`;
    const lg = document.createElement("legend");
    lg.textContent = item.prompt + (item.required ? "" : " (optional)");
    box.appendChild(lg);
    for (const sub of item.subscales) {
      const row = document.createElement("div");
      row.className = "tlx-scale";
      const title = document.createElement("div");
      title.className = "tlx-title"; title.id = `q-${sub.id}-label`;
      const strong = document.createElement("strong"); strong.textContent = sub.title;
      title.appendChild(strong);
      title.appendChild(document.createTextNode(` — ${sub.prompt}`));
      row.appendChild(title);
      const marks = document.createElement("div");
      marks.className = "tlx-marks";
      marks.setAttribute("role", "radiogroup");
      marks.setAttribute("aria-labelledby", title.id);
      for (let v = item.min; v <= item.max; v += item.step) {
        const l = document.createElement("label");
        const r = document.createElement("input");
        r.type = "radio"; r.name = sub.id; r.value = v;
        r.setAttribute("aria-label", `${v} of ${item.max}` +
          (v === item.min ? ` (${sub.labels[0]})` : v === item.max ? ` (${sub.labels[1]})` : ""));
        l.appendChild(r);
        l.className = v === (item.min + item.max) / 2 ? "mid" : "";
        marks.appendChild(l);
      }
      row.appendChild(marks);
      const ends = document.createElement("div");
      ends.className = "tlx-ends";
      for (const t of sub.labels) {
        const s = document.createElement("span"); s.textContent = t; ends.appendChild(s);
      }
      row.appendChild(ends);
      box.appendChild(row);
    }
    return box;
  }

  // The marked values, by stored id (unmarked scales are left out: the server says which).
  function answers(item) {
    const out = {};
    for (const sub of item.subscales) {
      const r = [...document.getElementsByName(sub.id)].find((x) => x.checked);
      if (r) out[sub.id] = Number(r.value);
    }
    return out;
  }

  return { build, answers };
})();
