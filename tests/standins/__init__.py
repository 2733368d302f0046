"""Stand-ins for hub-only remote-code VLMs (MiniCPM-Llama3-V-2.5, Qwen-VL-Chat).

The real models exist only as hub "remote code" (and are 8-10B parameters), so tests cannot run
them here. These stand-ins are small model folders with the same shape: ``config.json`` with an
``auto_map`` into Python files inside the folder, loaded by transformers' real
``trust_remote_code`` path, and a ``chat()`` with exactly the published signature and calling
behaviour. Their "model" is a real (tiny) ``PreTrainedModel``: a linear layer from the image's
mean colour to scores over the 81 canonical command answers and a few strategy sentences.
"""
from standins.build import write_minicpm_v25_standin, write_qwen_vl_chat_standin

__all__ = ["write_minicpm_v25_standin", "write_qwen_vl_chat_standin"]
