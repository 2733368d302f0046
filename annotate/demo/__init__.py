"""The bundled demo: generated driving scenes, the tiny demo VLM and ``realad demo``.

It stands beside the pipeline's core (sources -> backends -> engine -> parse -> encoder) and uses
it exactly as a real run does; nothing in the core imports it.

- :mod:`annotate.demo.scenes`: the scene generator (a seed -> image, commands, strategy text), over
  :mod:`annotate.demo.rules` (the attributes and the rules that decide each scene's commands) and
  :mod:`annotate.demo.drawing` (rendering);
- :mod:`annotate.demo.motion`: the ego motion a scene's commands imply, written into the demo's
  nuScenes layout so that ``realad reference`` reads the commands back;
- :mod:`annotate.demo.tiny`: tiny real transformers VLMs built offline from configs;
- :mod:`annotate.demo.train`: training of the bundled model (``python -m annotate.demo.train``);
- :mod:`annotate.demo.model`: the bundled model's folder (``--model demo``; package data);
- :mod:`annotate.demo.nuscenes_layout`: writes images and ego motion as a nuScenes table folder
  (the demo's dataset; tests and benchmarks build nuScenes fixtures with it);
- :mod:`annotate.demo.run`: what ``realad demo`` runs (:func:`~annotate.demo.run.run_demo`) and the
  helpers that score the model on scenes; the command itself is :mod:`annotate.cli.demo`.

Submodules load on demand: importing this package costs nothing (``realad demo`` imports
:mod:`annotate.demo.run` when it runs).
"""
