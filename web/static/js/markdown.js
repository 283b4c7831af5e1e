// Protocol texts (consent, instructions, debrief) as paragraphs: a small Markdown subset.
//
//   PsnMarkdown.into(element, text)   // replaces element's children
//   PsnMarkdown.render(text)          // -> DocumentFragment
//
// Blank lines separate paragraphs; single line breaks inside a paragraph are joined (a YAML
// block's wrapping is not the participant's line length); lines starting "- ", "* " or "+ "
// make a bulleted list, "1. " or "1) " a numbered one (an indented line continues an item);
// **bold**, *italic* or _italic_, [text](https://...) links (http and https only: any other
// scheme stays plain text), a backslash escapes the next character. Nothing else: no HTML.
// Safe by construction: the output is built with createElement and text nodes, never
// innerHTML, so a protocol text cannot inject markup or script.
(function () {
  "use strict";
  var BULLET = /^\s{0,3}[-*+]\s+(.*)$/, NUMBER = /^\s{0,3}\d{1,3}[.)]\s+(.*)$/;
  var LINK = /^\[([^\]\n]{1,500})\]\(\s*(https?:\/\/[^\s()<>]{1,2000})\s*\)/i;

  // Inline spans of one paragraph or list item: text nodes, <strong>, <em>, <a>.
  function inline(text, parent, depth) {
    var buf = "";
    function flush() { if (buf) { parent.appendChild(document.createTextNode(buf)); buf = ""; } }
    for (var i = 0; i < text.length;) {
      var ch = text[i], rest = text.slice(i);
      if (ch === "\\" && i + 1 < text.length && /[\\*_\[\]()`#+\-.!]/.test(text[i + 1])) {
        buf += text[i + 1]; i += 2; continue;
      }
      if (depth < 4 && rest.startsWith("**")) {
        var end = text.indexOf("**", i + 2);
        if (end > i + 2) {
          flush();
          var b = document.createElement("strong");
          inline(text.slice(i + 2, end), b, depth + 1);
          parent.appendChild(b); i = end + 2; continue;
        }
      }
      if (depth < 4 && (ch === "*" || ch === "_") && text[i + 1] && text[i + 1] !== " ") {
        var close = text.indexOf(ch, i + 1);
        // `_` only at word edges, so snake_case_names stay as they are
        var edge = ch === "*" || ((i === 0 || /\W/.test(text[i - 1])) &&
                                  (close + 1 >= text.length || /\W/.test(text[close + 1])));
        if (close > i + 1 && text[close - 1] !== " " && edge) {
          flush();
          var em = document.createElement("em");
          inline(text.slice(i + 1, close), em, depth + 1);
          parent.appendChild(em); i = close + 1; continue;
        }
      }
      if (ch === "[") {
        var m = LINK.exec(rest);
        if (m) {
          flush();
          var a = document.createElement("a");
          a.href = m[2];  // the pattern admits http(s) only
          a.target = "_blank"; a.rel = "noopener noreferrer";
          inline(m[1], a, depth + 1);
          parent.appendChild(a); i += m[0].length; continue;
        }
      }
      buf += ch; i += 1;
    }
    flush();
  }

  function render(text) {
    var frag = document.createDocumentFragment();
    var lines = String(text == null ? "" : text).replace(/\r\n?/g, "\n").split("\n");
    var para = null, list = null, item = null;
    function endPara() {
      if (para !== null) {
        var p = document.createElement("p");
        inline(para.join(" "), p, 0); frag.appendChild(p); para = null;
      }
    }
    function endItem() {
      if (item !== null) {
        var li = document.createElement("li");
        inline(item.join(" "), li, 0); list.appendChild(li); item = null;
      }
    }
    function endList() { endItem(); if (list) { frag.appendChild(list); list = null; } }
    lines.forEach(function (raw) {
      var line = raw.trim();
      if (!line) { endPara(); endList(); return; }
      var b = BULLET.exec(raw), n = b ? null : NUMBER.exec(raw);
      if (b || n) {
        endPara();
        var tag = b ? "ul" : "ol";
        if (list && list.tagName.toLowerCase() !== tag) endList();
        endItem();
        if (!list) list = document.createElement(tag);
        item = [(b || n)[1].trim()];
        return;
      }
      if (item !== null && /^\s/.test(raw)) { item.push(line); return; }  // continues the item
      endList();
      (para = para || []).push(line);
    });
    endPara(); endList();
    return frag;
  }

  function into(el, text) {
    while (el.firstChild) el.removeChild(el.firstChild);
    el.appendChild(render(text));
  }

  window.PsnMarkdown = { render: render, into: into };
})();
