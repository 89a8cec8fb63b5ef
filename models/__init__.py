"""The learned SAPIE-CBF (paper III.B-C).

Run time (numpy + onnxruntime): ``models.runtime.SapieFilter`` (``make_filter("sapie")``),
``models.features`` (input layout, feature map), ``models.cbf_qp`` (filter QP),
``models.metadata`` (model metadata). Training side (torch): ``models.sapie`` (network),
``models.data`` (scenes and labels from the planning dynamics), ``models.train``
(``swarm train``), ``models.export`` (ONNX + metadata), ``models.runtime_graph`` (the lean
h-only graph the run time calls). ``models.bench``: filter latency.
The shipped model lives in ``models/trained/``.
"""
