// realad report, review mode (realad report --review N): judge each field of a sample of frames by keyboard.
// No network, no libraries. The cards are in the page (#review .rcard, rendered and escaped by Python); what
// the download needs of them (key, set, the answers shown, page and store identity) is the JSON block
// #realad-review-data. The work lives in localStorage under "realad-review:<page id>" and is saved on every
// change, so a closed tab or a reload loses nothing. Notes are only ever read and written as .value (text).
(function () {
  "use strict";
  var dataEl = document.getElementById("realad-review-data");
  var section = document.getElementById("review");
  if (!dataEl || !section) { return; }
  var data = JSON.parse(dataEl.textContent);
  var FIELDS = data.fields;
  var cards = Array.prototype.slice.call(section.querySelectorAll(".rcard"));
  var storeKey = "realad-review:" + data.page.id;
  var nameInput = section.querySelector("#review-name");
  var msg = section.querySelector(".review-msg");
  var state = {reviewer: "", card: 0, field: 0, verdicts: {}};
  var persistent = true;

  function load() {
    try {
      var saved = window.localStorage.getItem(storeKey);
      if (saved) {
        var s = JSON.parse(saved);
        if (s && typeof s === "object" && s.verdicts && typeof s.verdicts === "object") {
          state.reviewer = typeof s.reviewer === "string" ? s.reviewer : "";
          state.card = Math.min(Math.max(0, s.card | 0), Math.max(0, cards.length - 1));
          state.field = Math.min(Math.max(0, s.field | 0), FIELDS.length - 1);
          state.verdicts = s.verdicts;
        }
      }
    } catch (e) {
      persistent = false;
    }
  }

  function save() {
    try {
      window.localStorage.setItem(storeKey, JSON.stringify(state));
    } catch (e) {
      persistent = false;
      say("This browser does not keep the work of this page (local storage refused): download the reviews often.");
    }
  }

  function say(text) { if (msg) { msg.textContent = text; } }

  function id(i, field) { return data.cards[i].annotation_set + "|" + data.cards[i].key + "|" + field; }

  function fieldEl(i, f) { return cards[i].querySelector('.rfield[data-field="' + FIELDS[f] + '"]'); }

  function render() {
    var judged = 0, complete = 0;
    cards.forEach(function (card, i) {
      card.classList.toggle("current", i === state.card);
      var n = 0;
      FIELDS.forEach(function (field, f) {
        var el = fieldEl(i, f);
        var v = state.verdicts[id(i, field)] || null;
        el.classList.toggle("selected", i === state.card && f === state.field);
        el.setAttribute("data-verdict", v ? v.verdict : "");
        el.querySelector(".verdict").textContent = v ? v.verdict : "";
        var sel = el.querySelector("select");
        if (sel) { sel.value = v && v.corrected ? v.corrected : ""; }
        var note = el.querySelector("input.note");
        if (note && document.activeElement !== note) { note.value = v ? v.note : ""; }
        if (v) { n += 1; }
      });
      judged += n;
      if (n === FIELDS.length) { complete += 1; }
      card.setAttribute("data-judged", String(n));
    });
    var total = cards.length * FIELDS.length;
    var fill = section.querySelector(".progress-fill");
    if (fill) { fill.style.width = (total ? 100 * judged / total : 0).toFixed(1) + "%"; }
    var text = section.querySelector(".progress-text");
    if (text) {
      text.textContent = judged + " of " + total + " fields judged · " + complete + " of " + cards.length +
        " frames complete";
    }
    var pos = section.querySelector(".review-pos");
    if (pos) { pos.textContent = "frame " + (cards.length ? state.card + 1 : 0) + " of " + cards.length; }
    section.setAttribute("data-judged", String(judged));
  }

  function current() { return state.verdicts[id(state.card, FIELDS[state.field])] || null; }

  function setVerdict(verdict, corrected) {
    if (!cards.length) { return; }
    var key = id(state.card, FIELDS[state.field]);
    var old = state.verdicts[key];
    state.verdicts[key] = {verdict: verdict, corrected: verdict === "wrong" ? (corrected || null) : null,
                           note: old ? old.note : "", time: new Date().toISOString()};
    save();
    render();
  }

  function clearVerdict() {
    delete state.verdicts[id(state.card, FIELDS[state.field])];
    save();
    render();
  }

  function cycleCorrection(step) {
    var sel = fieldEl(state.card, state.field).querySelector("select");
    if (!sel) { say("a strategy has no options: say what it should be in a note (e)"); return; }
    var values = Array.prototype.map.call(sel.options, function (o) { return o.value; });
    var v = current();
    var at = values.indexOf(v && v.corrected ? v.corrected : "");
    var next = values[(at + step + values.length) % values.length];
    setVerdict("wrong", next || null);
  }

  function move(dCard, dField) {
    if (!cards.length) { return; }
    var card = Math.min(Math.max(0, state.card + dCard), cards.length - 1);
    state.field = card !== state.card ? 0 : Math.min(Math.max(0, state.field + dField), FIELDS.length - 1);
    state.card = card;  // a new frame starts at its first field
    save();
    render();
    if (dCard) { cards[state.card].scrollIntoView({block: "nearest"}); }
  }

  function setNote(input, i, f) {
    var key = id(i, FIELDS[f]);
    var v = state.verdicts[key];
    if (!v) {  // a note belongs to a verdict
      input.value = "";
      say("Judge the field first (y, n or u), then add a note (e).");
      return;
    }
    v.note = input.value;
    v.time = new Date().toISOString();
    save();
    render();
  }

  function download() {
    state.reviewer = nameInput.value.trim();
    save();
    if (!state.reviewer) {
      say("Type your name first (it goes into the file), then download again.");
      nameInput.focus();
      return;
    }
    var verdicts = [];
    data.cards.forEach(function (c, i) {
      FIELDS.forEach(function (field) {
        var v = state.verdicts[id(i, field)];
        if (!v) { return; }
        verdicts.push({key: c.key, annotation_set: c.annotation_set, field: field, verdict: v.verdict,
                       corrected: v.corrected || null, note: v.note || "", time: v.time,
                       annotation: c.answers[field] === undefined ? null : c.answers[field]});
      });
    });
    var doc = {format: data.format, version: data.version, reviewer: state.reviewer,
               saved_at: new Date().toISOString(), page: data.page, store: data.store, verdicts: verdicts};
    var blob = new Blob([JSON.stringify(doc, null, 1) + "\n"], {type: "application/json"});
    var a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = "reviews-" + state.reviewer.replace(/[^A-Za-z0-9_.-]+/g, "_") + "-" + data.page.id.slice(0, 8) + ".json";
    document.body.appendChild(a);
    a.click();
    a.remove();
    say("Downloaded " + verdicts.length + " verdict(s) as " + a.download +
        (persistent ? "; the work stays in this browser too." : "."));
  }

  function enter() {
    document.body.classList.add("reviewing");
    section.scrollIntoView({block: "start"});
    render();
    if (!nameInput.value.trim()) { nameInput.focus(); } else { section.focus(); }
  }

  function leave() {
    document.body.classList.remove("reviewing");
  }

  function typing(el) {
    return el && (el.tagName === "INPUT" || el.tagName === "SELECT" || el.tagName === "TEXTAREA");
  }

  document.addEventListener("keydown", function (ev) {
    if (ev.ctrlKey || ev.metaKey || ev.altKey) { return; }
    var reviewing = document.body.classList.contains("reviewing");
    if (typing(ev.target)) {
      if (ev.key === "Enter" || ev.key === "Escape") {
        ev.target.blur();
        section.focus();
        ev.preventDefault();
      }
      return;
    }
    if (!reviewing) {
      if (ev.key === "r") { enter(); ev.preventDefault(); }
      return;
    }
    var k = ev.key;
    if (!cards.length && k !== "Escape") {
      say("This page has no frames to review (realad report --review N draws frames whose command is valid).");
      return;
    }
    var handled = true;
    if (/^[1-9]$/.test(k) && Number(k) <= FIELDS.length) {
      state.field = Number(k) - 1; save(); render();
    } else if (k === "y" || k === "u") {  // judged: on to the next field of the frame
      setVerdict(k === "y" ? "right" : "unsure");
      if (state.field < FIELDS.length - 1) { move(0, 1); }
    } else if (k === "n") {  // stays on the field, for c (corrected option) and e (note)
      var v = current();
      setVerdict("wrong", v && v.verdict === "wrong" ? v.corrected : null);
    } else if (k === "c") {
      cycleCorrection(1);
    } else if (k === "C") {
      cycleCorrection(-1);
    } else if (k === "e") {
      if (current()) {
        fieldEl(state.card, state.field).querySelector("input.note").focus();
      } else {
        say("Judge the field first (y, n or u), then add a note (e).");
      }
    } else if (k === "Backspace" || k === "Delete") {
      clearVerdict();
    } else if (k === "ArrowRight") {
      move(1, 0);
    } else if (k === "ArrowLeft") {
      move(-1, 0);
    } else if (k === "ArrowDown") {
      move(0, 1);
    } else if (k === "ArrowUp") {
      move(0, -1);
    } else if (k === "d") {
      download();
    } else if (k === "Escape") {
      leave();
    } else {
      handled = false;
    }
    if (handled) { ev.preventDefault(); }
  });

  cards.forEach(function (card, i) {
    FIELDS.forEach(function (field, f) {
      var el = fieldEl(i, f);
      el.addEventListener("click", function () { state.card = i; state.field = f; save(); render(); });
      var sel = el.querySelector("select");
      if (sel) {
        sel.addEventListener("change", function () {
          state.card = i; state.field = f;
          if (sel.value) { setVerdict("wrong", sel.value); } else { render(); }
        });
      }
      var note = el.querySelector("input.note");
      note.addEventListener("input", function () { setNote(note, i, f); });
    });
  });
  nameInput.addEventListener("input", function () { state.reviewer = nameInput.value; save(); });
  section.querySelector(".review-start").addEventListener("click", enter);
  section.querySelector(".review-exit").addEventListener("click", leave);
  section.querySelector(".review-download").addEventListener("click", download);
  section.querySelector(".review-prev").addEventListener("click", function () { move(-1, 0); });
  section.querySelector(".review-next").addEventListener("click", function () { move(1, 0); });

  // another tab of the same page saved: take its work, so neither tab overwrites the other's
  window.addEventListener("storage", function (ev) {
    if (ev.key === storeKey) { load(); nameInput.value = state.reviewer; render(); }
  });
  load();
  nameInput.value = state.reviewer;
  render();
  if (!persistent) { say("This browser does not keep the work of this page (local storage refused): download often."); }
  if (window.location.hash === "#review") { enter(); }
  section.setAttribute("data-review-ready", "1");
})();
