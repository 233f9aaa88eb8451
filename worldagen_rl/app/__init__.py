"""The application floor, under the ``worldagen`` command (:mod:`worldagen_rl.cli`): the jobs that chain the
floors below (``collect``, ``quickstart``) and the study runner; nothing below imports it."""
