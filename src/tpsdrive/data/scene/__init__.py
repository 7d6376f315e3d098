"""Structured scene understanding s_t (paper Sec. 3.3): template, rule labeler, VLM labeler, review file.

The paper's first reasoning stage emits s_t, "a template-constrained scene description and
underlying physics rules" over "a predefined vocabulary" (area type, road topology, lighting,
physical constraints such as braking capability), supervised with cross-entropy against
annotations that a large VLM produced "from raw sensor inputs and contextual metadata,
followed by manual inspection". This module is that vocabulary and both annotators.

    template.py      the vocabulary, SceneStruct, SceneTemplate and its grammar (what vlm/ imports)
    rules.py         RuleLabeler: s_t from what exists at t
    vlm_labeler.py   VLMLabeler: s_t from a vision-language model
    review.py        the review file pairing both, and `label_reader`
"""
