// realad report: gallery filters. No network, no libraries. Cards carry data-direction, data-lane,
// data-speed, data-emergency (an option or "(invalid)") and data-flags (space separated: invalid,
// error, regenerated, refdiff); each filter bar names its gallery in data-gallery.
(function () {
  "use strict";
  function applyFilter(bar) {
    var gallery = document.getElementById(bar.getAttribute("data-gallery"));
    if (!gallery) { return; }
    var wanted = {};
    bar.querySelectorAll("select[data-field]").forEach(function (sel) {
      if (sel.value !== "") { wanted[sel.getAttribute("data-field")] = sel.value; }
    });
    var cards = gallery.querySelectorAll(".card");
    var shown = 0;
    cards.forEach(function (card) {
      var ok = true;
      Object.keys(wanted).forEach(function (field) {
        if (field === "flags") {
          if ((" " + (card.getAttribute("data-flags") || "") + " ").indexOf(" " + wanted[field] + " ") < 0) { ok = false; }
        } else if (card.getAttribute("data-" + field) !== wanted[field]) {
          ok = false;
        }
      });
      card.classList.toggle("hidden", !ok);
      if (ok) { shown += 1; }
    });
    var out = bar.querySelector(".shown");
    if (out) { out.textContent = shown + " of " + cards.length + " frames shown"; }
  }

  function setFilter(galleryId, field, value) {
    var bar = document.querySelector('.filters[data-gallery="' + galleryId + '"]');
    if (!bar) { return; }
    bar.querySelectorAll("select[data-field]").forEach(function (sel) {
      sel.value = sel.getAttribute("data-field") === field ? value : "";
    });
    applyFilter(bar);
    bar.scrollIntoView({block: "start"});
  }

  document.querySelectorAll(".filters[data-gallery]").forEach(function (bar) {
    bar.querySelectorAll("select[data-field]").forEach(function (sel) {
      sel.addEventListener("change", function () { applyFilter(bar); });
    });
    var reset = bar.querySelector("button.reset");
    if (reset) {
      reset.addEventListener("click", function () {
        bar.querySelectorAll("select[data-field]").forEach(function (sel) { sel.value = ""; });
        applyFilter(bar);
      });
    }
    applyFilter(bar);
  });
  // a bar of a command chart filters its set's gallery to that option
  document.querySelectorAll("button.bar[data-gallery]").forEach(function (btn) {
    btn.addEventListener("click", function () {
      setFilter(btn.getAttribute("data-gallery"), btn.getAttribute("data-field"), btn.getAttribute("data-value"));
    });
  });
  document.documentElement.setAttribute("data-report-ready", "1");
})();
