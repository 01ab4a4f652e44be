"""TopicFM-fast and TopicFM+ (Giang, Song, Jo: "TopicFM+: Boosting Accuracy and Efficiency of Topic-Assisted
Feature Matching"), inference only, loading the authors' released checkpoints.

Parts: ``backbone`` (FPN, 1/8 and 1/2 maps), ``topic_transformer`` (context pooling, topic inference,
context merging), ``coarse_matching`` (dual-softmax, threshold, border, mutual NN; chunked),
``fine_matching`` (MLP-Mixer refinement with the self-detector), ``model`` (the network),
``weights`` (strict checkpoint loading), ``topic_picture`` (covisible-topic visualisation). The
matcher wrapper is ``pipeline.matchers.topicfm.TopicFMMatcher``; it calls
``TopicFM.prepare_for_inference()`` (BatchNorm folded, channels_last) after loading, and picks the
precision (``precision``: auto | fp32 | fp16 | bf16). The raw network stays bit-exact with the authors'.
"""

from pipeline.topicfm.model import TopicFM, default_conf
from pipeline.topicfm.topic_picture import save_topic_picture
from pipeline.topicfm.weights import CheckpointMismatchError, WeightsNotFoundError, load_topicfm

__all__ = [
    "CheckpointMismatchError",
    "TopicFM",
    "WeightsNotFoundError",
    "default_conf",
    "load_topicfm",
    "save_topic_picture",
]
