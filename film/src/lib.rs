//! FiLM, FiLM*, multihead layers and conditioning encoders on candle-nn (being written).
