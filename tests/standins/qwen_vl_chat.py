"""Stand-in for Qwen-VL-Chat's remote code (config, model, tokenizer).

``QWenTokenizer.from_list_format`` and ``QWenLMHeadModel.chat`` keep the published signatures:
the query names the image by path inside ``<img>...</img>``, ``chat`` returns
``(response, history)``, its generation settings come from ``generation_config`` (the model's
own by default: do_sample with top_p 0.3) overridden by keyword arguments.
"""
import re

from PIL import Image
from transformers import GenerationMixin, PretrainedConfig, PreTrainedTokenizerFast

from .standin_core import StandInModel, mean_colour, truncate


class StandInQWenConfig(PretrainedConfig):
    model_type = "qwen_standin"

    def __init__(self, visual: dict | None = None, **kwargs):
        self.visual = visual or {"image_size": 448, "patch_size": 14}
        super().__init__(**kwargs)


class StandInQWenTokenizer(PreTrainedTokenizerFast):
    def from_list_format(self, list_format):
        text = ''
        num_images = 0
        for ele in list_format:
            if 'image' in ele:
                num_images += 1
                text += f'Picture {num_images}: '
                text += '<img>' + ele['image'] + '</img>'
                text += '\n'
            elif 'text' in ele:
                text += ele['text']
            elif 'box' in ele:
                raise NotImplementedError("stand-in: boxes are not used by this project")
            else:
                raise ValueError("Unsupport element: " + str(ele))
        return text


class StandInQWenLMHeadModel(StandInModel, GenerationMixin):
    config_class = StandInQWenConfig

    def chat(
        self,
        tokenizer,
        query,
        history,
        system="You are a helpful assistant.",
        append_history=True,
        stream=None,
        stop_words_ids=None,
        generation_config=None,
        **kwargs,
    ):
        generation_config = generation_config if generation_config is not None else self.generation_config
        assert stream is None, "stream is deprecated in Qwen-VL-Chat; use chat_stream"
        if history is None:
            history = []
        else:
            history = list(history)
        settings = generation_config.to_dict()
        settings.update(kwargs)
        paths = re.findall(r"<img>(.*?)</img>", query)
        if len(paths) != 1:
            raise ValueError(f"stand-in expects exactly one <img> in the query, got {len(paths)}")
        with Image.open(paths[0]) as im:
            colour = mean_colour(im)
        prompt = re.sub(r"Picture \d+: <img>.*?</img>\n", "", query)
        response = self.head.answer(
            colour,
            prompt,
            do_sample=bool(settings.get("do_sample")),
            temperature=float(settings.get("temperature") or 1.0),
            top_p=float(settings.get("top_p") or 1.0),
        )
        response = truncate(response, tokenizer, int(settings.get("max_new_tokens") or 512))
        if append_history:
            history.append((query, response))
        return response, history
