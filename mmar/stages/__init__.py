"""The trained stages: one thin LightningModule per stage (:class:`~mmar.stages.base.Stage`),
wiring a model, its losses and metrics. A stage's product is a plain network, written and read by
:mod:`mmar.models.checkpoint`; which stages a model family has is :mod:`mmar.families`."""
